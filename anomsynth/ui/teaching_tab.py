"""The Teaching tab: every guidance mode on the analytic 1-D Gaussian (:mod:`anomsynth.ui.teaching`)."""

from __future__ import annotations

import gradio as gr

from anomsynth.diffusion.edit_config import SAMPLERS
from anomsynth.errors import AnomsynthError
from anomsynth.ui.teaching import EXPLANATION, toy_comparison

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
