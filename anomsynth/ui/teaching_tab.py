"""The Teaching tabs: every guidance mode on the analytic 1-D Gaussian (:mod:`anomsynth.ui.teaching`)
and on a 2-D Gaussian mixture (:mod:`anomsynth.ui.teaching2d`), against the exact answer."""

from __future__ import annotations

import json
import shutil
import tempfile

import gradio as gr

from anomsynth.diffusion.edit_config import SAMPLERS
from anomsynth.diffusion.toy2d import DEFAULT_PRESET, PRESETS
from anomsynth.errors import AnomsynthError
from anomsynth.ui.teaching import EXPLANATION, toy_comparison
from anomsynth.ui.teaching2d import (
    LESSON,
    clickable_picture,
    data_point,
    mixture_comparison,
    trajectory_figure,
    write_paths_recording,
)

TEACHING_INTRO = """### Guidance on a 1-D Gaussian, against the exact answer
The prior is q(x) = N(m, s²) and the denoiser is its closed form, so no network error enters.
Two errors are left: the sampler's own (a finite number of steps; even `ideal`, the exact
guidance, misses the target's variance — the right-hand plot, in closed form) and each guidance
mode's. Every mode runs with the same noise; the red curve is the exact target
q(x)·exp(−λ(x−y)²). Change anything: the plots and the table update."""


def toy_outputs(lam, prior_mean, prior_std, y, sampler, steps, samples):
    """The plot and the table, or (a value the tab cannot run) a one-line message in place of the plot."""
    try:
        numbers = [None if v is None else float(v) for v in (lam, prior_mean, prior_std, y, steps, samples)]
        if any(v is None for v in numbers):
            raise AnomsynthError("every control needs a value")
        lam, prior_mean, prior_std, y, steps, samples = numbers
        fig, text, _ = toy_comparison(lam, prior_mean, prior_std, y, str(sampler), int(steps), int(samples))
    except (AnomsynthError, TypeError, ValueError, OverflowError) as error:
        return gr.update(visible=False), f"⚠ {error}"
    return gr.update(value=fig, visible=True), text


def teaching_tab(demo: gr.Blocks) -> None:
    gr.Markdown(TEACHING_INTRO)
    with gr.Row():
        with gr.Column(scale=1, min_width=280):
            lam = gr.Slider(0.0, 20.0, value=2.0, step=0.1, label="λ (guidance strength)", elem_id="toy-lam")
            prior_mean = gr.Number(0.5, label="prior mean m")
            prior_std = gr.Number(0.3, label="prior std s (> 0)", elem_id="toy-std")  # checked by the handler
            y = gr.Number(-0.5, label="input y")
            sampler = gr.Dropdown(list(SAMPLERS), value="ddim", label="sampler")
            steps = gr.Slider(10, 1000, value=50, step=10, label="steps")
            samples = gr.Slider(200, 5000, value=1000, step=100, label="samples per mode")
            gr.Markdown(EXPLANATION)
        with gr.Column(scale=3):
            plot = gr.Plot(label="all modes vs the exact target; |g| against t", elem_id="toy-plot", show_label=False)
            table = gr.Markdown(elem_id="toy-table")

    controls = [lam, prior_mean, prior_std, y, sampler, steps, samples]
    for control in controls:  # every change redraws; a burst of changes runs only the last one
        control.change(toy_outputs, controls, [plot, table], trigger_mode="always_last", api_visibility="private",
                       concurrency_id="toy")
    demo.load(toy_outputs, controls, [plot, table], api_name="toy")


TEACHING2D_INTRO = """### Guidance on a 2-D Gaussian mixture, against the exact answer
The prior is a mixture of K weighted 2-D Gaussians; its denoiser E[x0 | x_t], the guided target
p(x0)·exp(−λ‖x0 − y‖²) (a mixture again, reweighted) and the ideal guidance are closed forms, and
every mode runs through the same sampler code as the image model. Pick a preset or edit the
mixture (JSON: weight, mean, cov per component) and move the input y. Each panel: a mode's
samples over the exact target's contours; the bars: the mass each mode puts on each component
against the target's; the table adds the share of samples outside the target's 99.9 % ellipses
(dragged off the data); *d*: the sliced Wasserstein-1 distance to the target with its 95 %
interval (an exact sample of the same size scores the floor in the title). `ideal` at these
steps is the sampler's own baseline."""


def preset_values(name):
    """A preset's mixture JSON, y1, y2, λ and what to look for."""
    if name not in PRESETS:
        raise gr.Error(f"unknown preset {name!r}")
    components, y, lam, note = PRESETS[name]
    return json.dumps(components), y[0], y[1], lam, f"*{note}*"


def toy2d_outputs(components, y1, y2, lam, sampler, steps, samples, record, step, previous):
    """The samples figure, the table, the state, the scrubber, the recording; or (a value the tab
    cannot run) a one-line message in place of the figure."""
    if previous and previous.get("folder"):  # the previous run's recording (Gradio serves its own copy)
        shutil.rmtree(previous["folder"], ignore_errors=True)
    try:
        numbers = [None if v is None else float(v) for v in (y1, y2, lam, steps, samples)]
        if any(v is None for v in numbers):
            raise AnomsynthError("every control needs a value")
        y1, y2, lam, steps, samples = numbers
        fig, text, state = mixture_comparison(str(components), y1, y2, lam, str(sampler), int(steps), int(samples))
        picture, state["panels"] = clickable_picture(fig)  # a click on a panel places y (place_input)
        recording = None
        if record:
            state["folder"] = tempfile.mkdtemp(prefix="anomsynth-toy2d-")
            recording = write_paths_recording(state["result"], state["folder"])
    except (AnomsynthError, TypeError, ValueError, OverflowError) as error:
        return (gr.update(visible=False), f"⚠ {error}", None, gr.update(), gr.update(visible=False),
                gr.update(value=None, visible=False))
    total = int(steps)
    scrub = gr.update(maximum=total, value=min(int(step or 0), total))
    return (gr.update(value=picture, visible=True), text, state, scrub, gr.update(visible=True),
            gr.update(value=recording, visible=recording is not None))


def place_input(state, evt: gr.SelectData):
    """A click on a panel of the samples figure: y₁, y₂ there (two decimals); elsewhere nothing."""
    point = data_point(state.get("panels", []), *evt.index) if state and evt.index else None
    if point is None:
        return gr.update(), gr.update()
    return round(point[0], 2), round(point[1], 2)


def toy2d_paths(state, step):
    """The trajectory figure at ``step`` (0: x_T; the last: the result) from the last run's state."""
    if not state or "result" not in state:
        return gr.update(visible=False)
    return gr.update(value=trajectory_figure(state, int(step or 0)), visible=True)


def teaching2d_tab(demo: gr.Blocks) -> None:
    components, y, lam_default, note = PRESETS[DEFAULT_PRESET]
    gr.Markdown(TEACHING2D_INTRO)
    with gr.Row():
        with gr.Column(scale=1, min_width=300):
            preset = gr.Dropdown(list(PRESETS), value=DEFAULT_PRESET, label="preset", elem_id="toy2d-preset")
            preset_note = gr.Markdown(f"*{note}*", elem_id="toy2d-note")
            mixture = gr.Textbox(json.dumps(components), lines=4, label="mixture (JSON)", elem_id="toy2d-mixture")
            with gr.Row():
                y1 = gr.Number(y[0], label="input y₁", elem_id="toy2d-y1")
                y2 = gr.Number(y[1], label="input y₂", elem_id="toy2d-y2")
            lam = gr.Slider(0.0, 20.0, value=lam_default, step=0.1, label="λ (guidance strength)",
                            elem_id="toy2d-lam")
            sampler = gr.Dropdown(list(SAMPLERS), value="ddim", label="sampler", elem_id="toy2d-sampler")
            steps = gr.Slider(10, 1000, value=50, step=10, label="steps", elem_id="toy2d-steps")
            samples = gr.Slider(200, 5000, value=500, step=100, label="samples per mode", elem_id="toy2d-samples")
            record = gr.Checkbox(False, label="Rerun recording of the paths' 2-D points per step",
                                 elem_id="toy2d-record")
            rrd = gr.File(label="Rerun recording (.rrd)", visible=False, elem_id="toy2d-rrd")
            with gr.Accordion("Lesson", open=True):
                gr.Markdown(LESSON, elem_id="toy2d-lesson")
        with gr.Column(scale=3):
            plot = gr.Image(elem_id="toy2d-plot", show_label=False, interactive=False, type="numpy",
                            format="png", buttons=["download", "fullscreen"])
            gr.Markdown("*Click a panel to place the input y there.*", elem_id="toy2d-click-note")
            table = gr.Markdown(elem_id="toy2d-table")
            step = gr.Slider(0, 50, value=25, step=1, label="step (0: x_T; the last: the result)",
                             elem_id="toy2d-step")
            paths = gr.Plot(elem_id="toy2d-paths", show_label=False)
    state = gr.State(None)

    controls = [mixture, y1, y2, lam, sampler, steps, samples, record]
    outputs = [plot, table, state, step, paths, rrd]

    # one listener for the controls (a burst of changes runs only the last one); the mixture's text
    # redraws when it is left or submitted, not at every keystroke; a preset sets it and redraws
    triggers = [mixture.blur, mixture.submit, *[c.change for c in controls[1:]]]
    gr.on(triggers, toy2d_outputs, [*controls, step, state], outputs, trigger_mode="always_last",
          api_visibility="private", concurrency_id="toy2d").then(
        toy2d_paths, [state, step], [paths], api_visibility="private")
    preset.input(preset_values, [preset], [mixture, y1, y2, lam, preset_note], api_visibility="private").then(
        toy2d_outputs, [*controls, step, state], outputs, api_visibility="private", concurrency_id="toy2d").then(
        toy2d_paths, [state, step], [paths], api_visibility="private")
    plot.select(place_input, [state], [y1, y2], api_visibility="private")  # y's change redraws
    step.input(toy2d_paths, [state, step], [paths], trigger_mode="always_last", api_visibility="private",
               concurrency_id="toy2d-paths")
    demo.load(toy2d_outputs, [*controls, step, state], outputs, api_name="toy2d").then(
        toy2d_paths, [state, step], [paths], api_visibility="private")
