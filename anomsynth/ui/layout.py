"""The page's components, by name: the controls column and the results column of the Detect tab.

Each function adds its components to ``c`` (``{name: component}``); the names of the inputs and
outputs are :data:`anomsynth.ui.page.INPUT_NAMES` and ``OUTPUT_NAMES``, buttons end in ``_button``.
"""

from __future__ import annotations

import logging

import gradio as gr
import numpy as np

from anomsynth.diffusion.edit_config import EDIT_PRESETS, PRESET_NOTES
from anomsynth.ui.controls import control_choices, control_range, model_choices
from anomsynth.ui.model_pool import SOURCES, model_defaults
from anomsynth.viz import resize_nearest, side_by_side

log = logging.getLogger("anomsynth.app")
GUIDANCE_CHOICES = control_choices("guidance")
FEATURES_INFO = ("fused (CIELAB + texture + RGB difference, the default), lab, texture, unet, rgb, rgbdiff and ssim "
                 "always run here")

INTRO = """# anomsynth — anomalies by synthesis
A diffusion model trained on anomaly-free off-road scenes **edits** your image with
similarity-guided reverse diffusion: in-distribution pixels stay, out-of-distribution objects are
replaced. Where the edit changed the image (in a feature space, averaged over segments) is the
**anomaly map**. Click an example (its ground truth in green) or upload an image, then **Run**."""

CSS = """.panel img { width: 100%; height: 100%; object-fit: contain; }
#live-xt img, #live-mu0 img, #live-grad img { image-rendering: pixelated; }
.caption p { font-size: 0.82em; color: var(--body-text-color-subdued); margin: 0; line-height: 1.25; }
#stop-button:disabled, #stop-button[disabled] { opacity: 0.3; filter: grayscale(1); }
#examples .caption-label { font-size: 0.75em; white-space: normal; }
#examples .grid-wrap { padding: 4px; overflow: visible; max-height: none; }
#examples .grid-container { gap: 6px; }
#domain-notice { border: 2px solid #d62728; border-radius: 6px; padding: 4px 10px; background: #fff1f0; }"""

CAPTIONS = {
    "live": "x_t is the noisy image at step t, mu0(x_t) the model's current guess of the clean image, |g| where the "
            "guidance pulls (per-pixel norm, log colour scale shared by all steps). At the model's resolution.",
    "input": "the input, as analysed.",
    "edited": "the edit, shown as the input plus the model's change (made at {size}, the model's resolution, and "
              "upsampled), so what it left alone stays sharp; the zip also has the raw edit resized, which the "
              "analysis compares.",
    "tsne": "input | edited features in one joint t-SNE (PCA) embedding: equal colours mean similar features; "
            "colours that change mark what the edit changed.",
    "anomaly": "anomaly map: how much input and edit differ in the chosen feature space (default: CIELAB colour, "
               "texture and RGB, each minus the change expected of in-distribution content like the pixel's, then "
               "averaged), "
               "averaged over segments at four scales. Bright = changed more than such content is.",
    "mask": "the map thresholded (red) and, for examples, the ground-truth outline (green).",
    "inpainted": "What would the model put there? **Inpaint** re-synthesises the flagged (red) pixels without showing "
                 "them to the model and keeps the rest: an anomaly the map found turns into scene.",
    "perfect": "A bundled example's **clean twin** is the scene without its anomalies: the perfect edit. The same "
               "analysis given it, beside the map given the model's edit: where they differ, the edit is to blame, "
               "not the analysis.",
    "rgb": "plain RGB difference, for contrast: colour changes that are not anomalies show here too.",
    "segments": "the superpixel segments the map is averaged over.",
    "uncertainty": "how much the samples' maps disagree (per-pixel standard deviation; its own colour scale): "
                   "bright where another seed could give another answer.",
}


def image_panel(label: str, elem_id: str, height: int = 230, **kwargs) -> gr.Image:
    return gr.Image(label=label, elem_id=elem_id, height=height, interactive=False, format="png",
                    show_label=True, elem_classes=["panel"], **kwargs)


def caption(text: str) -> gr.Markdown:
    return gr.Markdown(text, elem_classes=["caption"])


def colourbar_image(**kwargs) -> gr.Image:
    return gr.Image(show_label=False, height=84, interactive=False, container=False, format="png", buttons=[],
                    **kwargs)


def example_gallery(examples) -> gr.Gallery:
    """Thumbnails (image | ground-truth mask) with the example's AP with the defaults."""
    from PIL import Image

    items = []
    for e in examples:
        image = np.asarray(Image.open(e.image_path).convert("RGB"))
        mask = np.repeat((e.mask * 255).astype(np.uint8)[..., None], 3, axis=2)
        h, w = image.shape[0] // 2, image.shape[1] // 2
        thumb = side_by_side(resize_nearest(image, (h, w)), resize_nearest(mask, (h, w)), gap=3)
        ap = f"AP {e.ap:.2f}" if e.ap is not None else "AP not measured"
        failure = " · failure" if "FAILURE" in e.caption else ""
        items.append((thumb, f"{e.name.replace('world-', '')} · {ap}{failure}"))
    return gr.Gallery(items, label="examples with ground truth (image | OOD mask, AP with the defaults); click to run",
                      elem_id="examples", columns=3, rows=2, height=300, allow_preview=False, object_fit="contain")


def example_notes(examples) -> str:
    return "  \n".join(f"**{e.name.replace('world-', '')}**: {e.caption}" for e in examples if e.caption)


def input_controls(c: dict, examples) -> None:
    """The image, the examples, Run and Stop."""
    c["image"] = gr.Image(label="image", type="filepath", image_mode=None, height=200,
                          sources=["upload", "webcam", "clipboard"], elem_id="input-image")
    with gr.Row():  # above the examples: on a 1280x720 screen Run is in view
        c["run_button"] = gr.Button("Run", variant="primary", elem_id="run-button")
        c["stop"] = gr.Button("Stop", variant="stop", elem_id="stop-button", interactive=False)
    c["gallery"] = example_gallery(examples) if examples else None
    if examples and example_notes(examples):
        with gr.Accordion("about the examples", open=False):
            gr.Markdown(example_notes(examples), elem_classes=["caption"])


def configuration_controls(c: dict, paper) -> None:
    """The built-in model or the paper's configuration (offered where its weights are on the server;
    else one line naming the files missing)."""
    from anomsynth.ui.paper_mode import BUILTIN

    choices = [BUILTIN, paper.label] if paper.ready else [BUILTIN]
    c["configuration"] = gr.Radio(choices, value=BUILTIN, label="configuration", elem_id="configuration",
                                  visible=paper.ready)
    c["paper_note"] = gr.Markdown(paper.note, elem_id="paper-note", elem_classes=["caption"])


def edit_controls(c: dict, defaults: dict, feature_choices: list) -> None:
    """The edit's and the analysis' settings, named after the library's fields."""
    # ranges and choices from the fields' declarations (anomsynth.ui.controls)
    c["strength"] = gr.Slider(**control_range("strength"), value=defaults["strength"], step=0.1, elem_id="strength",
                              label="guidance strength, log10 (authors' scale: 4 = 1e4)")
    c["steps"] = gr.Slider(**control_range("steps"), value=defaults["steps"], step=1, elem_id="steps",
                           label="reverse steps (0: the default, DDIM 8 per sample / DDPM all)")
    c["preset"] = gr.Radio(list(EDIT_PRESETS), value="default", elem_id="preset",
                           label="preset (sets the samples and steps below): "
                                 + "; ".join(f"{name}: {note}" for name, note in PRESET_NOTES.items()))
    c["samples"] = gr.Slider(**control_range("samples"), value=defaults["samples"], step=1, elem_id="samples",
                             label="samples (seeds; the map is their mean, the edit shown is the first)")
    with gr.Row():
        c["guidance"] = gr.Dropdown(GUIDANCE_CHOICES, value=defaults["guidance"], label="guidance mode")
        c["sampler"] = gr.Dropdown(control_choices("sampler"), value=defaults["sampler"], label="sampler")
    c["compare"] = gr.CheckboxGroup(GUIDANCE_CHOICES, value=[], elem_id="compare-modes",
                                    label="compare: also run these modes (same seed, same noise; one colour scale)")
    with gr.Row():
        c["t_start"] = gr.Number(defaults["t_start"], precision=0, **control_range("t_start"),
                                 label="t_start (0 = pure noise at T)")
        c["seed"] = gr.Number(defaults["seed"], precision=0, **control_range("seed"), label="seed", elem_id="seed")
    with gr.Row():
        c["features"] = gr.Dropdown(feature_choices, value=defaults["features"], label="feature space",
                                    elem_id="features", info=FEATURES_INFO)
        c["upsample"] = gr.Dropdown(control_choices("upsample"), value=defaults["upsample"],
                                    label="upsampler (bilateral: parameter-free, not FeatUp)")
    with gr.Row():
        c["segments"] = gr.Checkbox(defaults["segments"], label="segments (superpixel mean)")
        c["record"] = gr.Checkbox(False, label="Rerun recording", elem_id="record")
    with gr.Accordion("more settings", open=False):
        with gr.Row():
            c["eta"] = gr.Slider(**control_range("eta"), value=defaults["eta"], step=0.05, label="DDIM eta")
            c["robust_scale"] = gr.Number(defaults["robust_scale"], **control_range("robust_scale"),
                                          label="robust similarity scale c ([-1, 1] units; 0: the paper's squared "
                                                "difference)")
            c["evaluate_at"] = gr.Dropdown(control_choices("evaluate_at"), value=defaults["evaluate_at"],
                                           label="guidance evaluated at")
        c["embedding"] = gr.Dropdown(control_choices("embedding"), value=defaults["embedding"], label="feature view")


def model_controls(c: dict, allow_model_paths: bool) -> None:
    """Which model: the built-in one, or (where the operator allows it) a path."""
    with gr.Accordion("model", open=False, visible=allow_model_paths):
        m = model_defaults()
        c["source"] = gr.Radio(list(SOURCES), value=m["source"], label="model")
        c["model_path"] = gr.Textbox("", label="path (diffusers/anomsynth folder or model-N.pt)")
        with gr.Row():
            c["ddpm_dim"] = gr.Number(m["ddpm_dim"], precision=0, label="Unet dim")
            c["ddpm_mults"] = gr.Textbox(m["ddpm_mults"], label="dim_mults")
            c["ddpm_timesteps"] = gr.Number(m["ddpm_timesteps"], precision=0, label="timesteps")
        with gr.Row():
            c["ddpm_objective"] = gr.Dropdown(model_choices("objective"), value=m["ddpm_objective"],
                                              label="objective")
            c["ddpm_schedule"] = gr.Dropdown(model_choices("beta_schedule"), value=m["ddpm_schedule"],
                                             label="beta schedule")
            c["ddpm_size"] = gr.Textbox(m["ddpm_size"], label="image size HxW")


def live_panels(c: dict) -> None:
    """x_t, mu0(x_t) and |g| while sampling; the step scrubber afterwards."""
    with gr.Column(visible=False) as c["live"]:
        with gr.Row():
            c["x_t"] = image_panel("x_t", "live-xt", 140)
            c["mu0"] = image_panel("mu0(x_t)", "live-mu0", 140)
            c["grad"] = image_panel("|g|", "live-grad", 140)
        c["scrub"] = gr.Slider(1, 2, value=1, step=1, label="step (scrub through the last run)", visible=False,
                               elem_id="scrub")
        c["scrub_caption"] = caption(CAPTIONS["live"])


def map_panels(c: dict) -> None:
    """The anomaly map, the thresholded mask with its scores, Inpaint."""
    with gr.Row():
        with gr.Column(min_width=240):
            c["anomaly"] = image_panel("anomaly map", "panel-anomaly", 250)
            c["anomaly_bar"] = colourbar_image(elem_id="anomaly-bar")
            caption(CAPTIONS["anomaly"])
        with gr.Column(min_width=240):
            c["mask"] = image_panel("thresholded map", "panel-mask", 250)
            c["threshold"] = gr.Slider(0.0, 1.0, value=0.5, step=0.001, elem_id="threshold",
                                       label="threshold (anomaly score)")
            c["scores"] = gr.Markdown(elem_id="scores")
            caption(CAPTIONS["mask"])
        with gr.Column(min_width=240):
            c["inpainted"] = image_panel("the flagged pixels inpainted", "panel-inpainted", 250)
            c["inpaint_button"] = gr.Button("Inpaint the flagged pixels", elem_id="inpaint-button", size="sm")
            c["inpaint_status"] = gr.Markdown(elem_id="inpaint-status")
            caption(CAPTIONS["inpainted"])


def comparison_panels(c: dict) -> None:
    """Pins and the comparison figure; the perfect edit."""
    with gr.Row():
        c["pin_button"] = gr.Button("Pin this result (compare it with the next run)", elem_id="pin-button", size="sm")
        c["clear_button"] = gr.Button("Clear pins", size="sm")
        c["pins"] = gr.Markdown("nothing pinned", elem_id="pins")
    c["comparison"] = gr.Image(label="comparison: one colour scale, one threshold", elem_id="comparison",
                               visible=False, interactive=False, format="png")
    with gr.Row():
        with gr.Column(scale=1, min_width=200):
            c["perfect_button"] = gr.Button("Compare with a perfect edit (examples)", elem_id="perfect-button",
                                            size="sm")
            c["perfect_status"] = gr.Markdown(elem_id="perfect-status")
            caption(CAPTIONS["perfect"])
        with gr.Column(scale=3, min_width=400):
            c["perfect"] = image_panel("clean twin | map given it | map given the model's edit", "panel-perfect", 200)


def detail_panels(c: dict, size_text: str) -> None:
    """Input, edit, feature view, RGB difference, segments, the downloads and the command."""
    with gr.Row():
        for key, label in (("input", "input"), ("edited", "edited"), ("tsne", "feature view")):
            with gr.Column(min_width=160):
                c[key] = image_panel(label, f"panel-{key}", 180)
                caption(CAPTIONS[key].format(size=size_text))
    with gr.Row():
        with gr.Column(min_width=200):
            c["rgb"] = image_panel("RGB difference", "panel-rgb", 180)
            c["rgb_bar"] = colourbar_image()
            caption(CAPTIONS["rgb"])
        with gr.Column(min_width=200):
            c["segment_view"] = image_panel("segments", "panel-segments", 180)
            caption(CAPTIONS["segments"])
        with gr.Column(min_width=200, visible=False) as c["uncertainty_box"]:
            c["uncertainty"] = image_panel("uncertainty: std over the samples", "panel-uncertainty", 180)
            c["uncertainty_bar"] = colourbar_image(elem_id="uncertainty-bar")
            caption(CAPTIONS["uncertainty"])
    with gr.Row():
        c["download"] = gr.File(label="download all (.zip: images, .npy maps, settings.json, command.txt)",
                                elem_id="download")
        c["rrd"] = gr.File(label="Rerun recording (.rrd)", elem_id="rrd-file")
    c["command"] = gr.Markdown(elem_id="command")


DOMAIN_HELP = """The built-in model is a small diffusion model of a **synthetic 64×80 off-road world** (RUGD's
classes: trails, grass, trees, sky, and the objects that do not belong there). It edits an image
toward that world, and the anomalies are what it had to change. On anything else (a real photo, a
screenshot, a painting) it changes everything, so its map says nothing about anomalies.

The domain check asks, before Run, whether the image **as a whole** looks like that world: the image
is noised and denoised by the model and by a plain blur, and in each of its 80 patches the model's
error is compared with the blur's (content the model knows, it denoises better than a blur does);
each patch's colour is measured too. Three kinds of small model, all fitted on world scenes against
real photos, judge: a logistic model of the lower three quarters of the patches' errors and the
colours' spread, small convolutional nets that read the 64×80 image, and a net that reads the
image at its own resolution, where the world's renderer and a camera leave different fine
textures. The image is out when their weighted verdict says "not the world", or when it has no
colour. An anomaly covers a minority of a scene and is rendered like the rest of it, so most
scenes with a large object in them pass (59 of 64 in the held-out test).

What it is not: a detector of real off-road scenes, or a promise that a map of a passing image is
good. A real photo of grass or a field is the kind most likely to pass (in earlier versions of the
check such photos were the ones that passed; none of 714 tries on held-out photos passes now), so
a pass on a real outdoor photo is no proof that the map means anything. What to do with a real
photo: pick one of the examples to see the method at work, or run the paper's configuration (real
CLIP, SAM and the authors' RUGD checkpoint; on this page under **Configuration** where the server
has the weights, and on the command line with
`python -m anomsynth weights --fetch paper --dir DIR`). The check alone, for many files:
`python -m anomsynth domain FILE... --json`."""


def results_column(c: dict, size_text: str) -> None:
    c["status"] = gr.Markdown("Pick an example or upload an image, then press **Run**.", elem_id="status")
    c["domain_notice"] = gr.Markdown("", elem_id="domain-notice", visible=False)
    with gr.Accordion("About the model's world: what the domain check says", open=False, elem_id="domain-help"):
        gr.Markdown(DOMAIN_HELP)
    live_panels(c)
    with gr.Column(visible=False) as c["results"]:
        map_panels(c)
        comparison_panels(c)
        detail_panels(c, size_text)
    c["viewer"] = rerun_viewer()


def rerun_viewer():
    try:
        from gradio_rerun import Rerun
    except ImportError:  # the app works without the viewer; the .rrd download stays
        log.warning("gradio_rerun is not installed; the embedded Rerun viewer is off")
        return None
    return Rerun(label="Rerun recording", height=640, visible=False,
                 elem_id="rerun-viewer", panel_states={"blueprint": "collapsed", "selection": "collapsed"})
