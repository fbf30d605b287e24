"""anomsynth: anomaly detection by diffusion-guided synthesis, as an interactive Gradio app.

``python app.py`` serves it on http://127.0.0.1:7860 (Hugging Face Spaces runs this file too).
Upload an image (or click an example with ground truth); the default model edits it toward its
training distribution with similarity-guided reverse diffusion while x_t and mu0(x_t) stream into
the page, then the analysis shows where the edit changed the image: the anomaly map.

Environment: ``ANOMSYNTH_MODEL`` (what "built-in default" loads; default ``default``),
``ANOMSYNTH_DEVICE`` (auto | cpu | cuda), ``ANOMSYNTH_CONCURRENCY`` (requests run at once;
default 1 on CPU, 2 on a GPU), ``ANOMSYNTH_ALLOW_MODEL_PATHS`` (0 refuses user-given model paths),
``GRADIO_SERVER_NAME`` / ``GRADIO_SERVER_PORT``. The page is a thin layer: the controls are named
after the library's settings (:mod:`anomsynth.ui.controls`), the events are in
:mod:`anomsynth.ui.handlers`, and everything computed comes from :class:`anomsynth.pipeline.Detector`.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

os.environ.setdefault("GRADIO_ANALYTICS_ENABLED", "False")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("GRADIO_RUN_HISTORY", "False")  # Gradio's "Runs" page cannot show this app's outputs

import gradio as gr  # noqa: E402
import numpy as np  # noqa: E402

from anomsynth.diffusion.guidance import GUIDANCE_MODES  # noqa: E402
from anomsynth.diffusion.sampler import EVALUATION_POINTS, SAMPLERS  # noqa: E402
from anomsynth.errors import AnomsynthError  # noqa: E402
from anomsynth.ui import handlers  # noqa: E402
from anomsynth.ui.controls import default_values, feature_availability  # noqa: E402
from anomsynth.ui.examples import ground_truth_table, load_examples, twin_table  # noqa: E402
from anomsynth.ui.model_pool import SOURCES, ModelPool, auto_device, env_flag  # noqa: E402
from anomsynth.viz import resize_nearest, side_by_side  # noqa: E402

log = logging.getLogger("anomsynth.app")
ROOT = Path(__file__).resolve().parent
EXAMPLES_DIR = ROOT / "assets" / "examples"
GUIDANCE_CHOICES = [m for m in GUIDANCE_MODES if m != "ideal"]

# the event's inputs and outputs, by name (the API endpoint /detect takes INPUT_NAMES in this order)
SETTING_NAMES = ("strength", "steps", "samples", "guidance", "sampler", "t_start", "seed", "eta", "robust_scale",
                 "evaluate_at", "features", "upsample", "segments", "embedding")
INPUT_NAMES = ("image", *SETTING_NAMES, "compare", "record", "source", "model_path", "ddpm_dim", "ddpm_mults",
               "ddpm_objective", "ddpm_schedule", "ddpm_timesteps", "ddpm_size")
OUTPUT_NAMES = ("status", "stop", "live", "results", "x_t", "mu0", "grad", "scrub", "scrub_caption", "input", "edited",
                "tsne", "anomaly", "anomaly_bar", "threshold", "mask", "scores", "comparison", "rgb", "rgb_bar",
                "segment_view", "download", "command", "rrd", "viewer", "inpainted", "inpaint_status", "perfect",
                "perfect_status", "state")
API_OUTPUT_NAMES = tuple(n for n in OUTPUT_NAMES if n not in ("stop", "live", "results", "state"))  # what /detect returns

INTRO = """# anomsynth — anomalies by synthesis
A diffusion model trained on anomaly-free off-road scenes **edits** your image with
similarity-guided reverse diffusion: in-distribution pixels stay, out-of-distribution objects are
replaced. Where the edit changed the image (in a feature space, averaged over segments) is the
**anomaly map**. Click an example (its ground truth in green) or upload an image, then **Run**."""

CSS = """.panel img { width: 100%; height: 100%; object-fit: contain; }
#live-xt img, #live-mu0 img, #live-grad img { image-rendering: pixelated; }
.caption p { font-size: 0.82em; color: var(--body-text-color-subdued); margin: 0; line-height: 1.25; }
#stop-button:disabled, #stop-button[disabled] { opacity: 0.3; filter: grayscale(1); }
#examples .caption-label { font-size: 0.75em; white-space: normal; }"""

CAPTIONS = {
    "live": "x_t is the noisy image at step t, mu0(x_t) the model's current guess of the clean image, |g| where the "
            "guidance pulls (per-pixel norm, log colour scale shared by all steps). At the model's resolution.",
    "input": "the input, as analysed.",
    "edited": "the edit, shown as the input plus the model's change (made at {size}, the model's resolution, and "
              "upsampled), so what it left alone stays sharp; the zip also has the raw edit resized, which the analysis compares.",
    "tsne": "input | edited features in one joint t-SNE (PCA) embedding: equal colours mean similar features; "
            "colours that change mark what the edit changed.",
    "anomaly": "anomaly map: how much input and edit differ in the chosen feature space (default: CIELAB colour, "
               "texture and RGB, each minus the change expected of in-distribution content like the pixel's, then averaged), "
               "averaged over segments at four scales. Bright = changed more than such content is.",
    "mask": "the map thresholded (red) and, for examples, the ground-truth outline (green).",
    "inpainted": "What would the model put there? **Inpaint** re-synthesises the flagged (red) pixels without showing "
                 "them to the model and keeps the rest: an anomaly the map found turns into scene.",
    "perfect": "A bundled example's **clean twin** is the scene without its anomalies: the perfect edit. The same "
               "analysis given it, beside the map given the model's edit: where they differ, the edit is to blame, "
               "not the analysis.",
    "rgb": "plain RGB difference, for contrast: colour changes that are not anomalies show here too.",
    "segments": "the superpixel segments the map is averaged over.",
}


def _image(label: str, elem_id: str, height: int = 230, **kwargs) -> gr.Image:
    return gr.Image(label=label, elem_id=elem_id, height=height, interactive=False, format="png",
                    show_label=True, elem_classes=["panel"], **kwargs)


def _caption(text: str) -> gr.Markdown:
    return gr.Markdown(text, elem_classes=["caption"])


def _example_gallery(examples):
    """Thumbnails (image | ground-truth mask) with the example's AP with the defaults."""
    items = []
    for e in examples:
        from PIL import Image

        image = np.asarray(Image.open(e.image_path).convert("RGB"))
        mask = np.repeat((e.mask * 255).astype(np.uint8)[..., None], 3, axis=2)
        h, w = image.shape[0] // 2, image.shape[1] // 2
        thumb = side_by_side(resize_nearest(image, (h, w)), resize_nearest(mask, (h, w)), gap=3)
        ap = f"AP {e.ap:.2f}" if e.ap is not None else "AP not measured"
        failure = " · failure" if "FAILURE" in e.caption else ""
        items.append((thumb, f"{e.name.replace('world-', '')} · {ap}{failure}"))
    return gr.Gallery(items, label="examples with ground truth (image | OOD mask, AP with the defaults); click to run",
                      elem_id="examples", columns=2, height=290, allow_preview=False, object_fit="contain")


def _example_notes(examples) -> str:
    return "  \n".join(f"**{e.name.replace('world-', '')}**: {e.caption}" for e in examples if e.caption)


def build_app(model: str | Path | None = None, device: str | None = None, concurrency: int | None = None,
              examples_dir: str | Path | None = EXAMPLES_DIR, allow_model_paths: bool | None = None,
              stream_every: float | None = None, preload: bool = True) -> gr.Blocks:
    """The app as a ``gr.Blocks`` with its queue configured (launch it with ``demo.launch_kwargs``).

    ``model``: what "built-in default" loads (default ``$ANOMSYNTH_MODEL`` or ``"default"``);
    ``device``: auto | cpu | cuda; ``concurrency``: requests computed at once (others wait in the
    queue); ``stream_every``: seconds between streamed x_t/mu0 frames (default
    ``$ANOMSYNTH_STREAM_EVERY`` or 2: each streamed update costs the sampler time, measured by
    benchmarks/bench_app.py: 15 % overhead at 1 s, 6 % at 2 s).
    """
    try:
        stream_every = float(stream_every if stream_every is not None else os.environ.get("ANOMSYNTH_STREAM_EVERY", "2"))
    except ValueError:
        raise SystemExit(f"ANOMSYNTH_STREAM_EVERY must be a number of seconds, got {os.environ['ANOMSYNTH_STREAM_EVERY']!r}")
    model = str(model or os.environ.get("ANOMSYNTH_MODEL", "default"))
    device = device or os.environ.get("ANOMSYNTH_DEVICE", "auto")
    device = auto_device() if device == "auto" else device
    if concurrency is None:
        concurrency = int(os.environ.get("ANOMSYNTH_CONCURRENCY", "2" if device.startswith("cuda") else "1"))
    if allow_model_paths is None:
        allow_model_paths = env_flag("ANOMSYNTH_ALLOW_MODEL_PATHS", True)
    pool = ModelPool(model, device, allow_paths=allow_model_paths)
    startup_note, model_size = "", None
    if preload:
        try:
            model_size = pool.preload().image_size
        except AnomsynthError as error:  # the app still starts; runs with this model report it
            startup_note = f"⚠ {error}"
            log.warning("built-in model not loaded: %s", error)
    examples = load_examples(examples_dir) if examples_dir and Path(examples_dir).is_dir() else []
    ground_truths, twins = ground_truth_table(examples), twin_table(examples)
    unavailable = {name: why for name, why in feature_availability().items() if why}
    feature_choices = [(name if name not in unavailable else f"{name} — {unavailable[name]}", name)
                       for name in feature_availability()]
    defaults = default_values()
    size_text = "x".join(map(str, model_size)) if model_size else "its training size"

    with gr.Blocks(title="anomsynth — anomalies by synthesis") as demo:
        c: dict[str, gr.components.Component] = {"state": gr.State(handlers.Session())}
        gr.Markdown(INTRO)
        if startup_note:
            gr.Markdown(startup_note)
        with gr.Tab("Detect anomalies"):
            with gr.Row():
                with gr.Column(scale=1, min_width=340):
                    c["image"] = gr.Image(label="image", type="filepath", image_mode=None, height=220,
                                          sources=["upload", "webcam", "clipboard"], elem_id="input-image")
                    gallery = _example_gallery(examples) if examples else None
                    if examples and _example_notes(examples):
                        with gr.Accordion("about the examples", open=False):
                            gr.Markdown(_example_notes(examples), elem_classes=["caption"])
                    with gr.Row():
                        run_button = gr.Button("Run", variant="primary", elem_id="run-button")
                        c["stop"] = gr.Button("Stop", variant="stop", elem_id="stop-button", interactive=False)
                    c["strength"] = gr.Slider(2.0, 6.0, value=defaults["strength"], step=0.1, elem_id="strength",
                                              label="guidance strength, log10 (authors' scale: 4 = 1e4)")
                    c["steps"] = gr.Slider(0, 1000, value=defaults["steps"], step=1,
                                           label="reverse steps (0: the default, DDIM 8 per sample / DDPM all)",
                                           elem_id="steps")
                    c["samples"] = gr.Slider(1, 16, value=defaults["samples"], step=1, elem_id="samples",
                                             label="samples (seeds; the map is their mean, the edit shown is the first)")
                    with gr.Row():
                        c["guidance"] = gr.Dropdown(GUIDANCE_CHOICES, value=defaults["guidance"], label="guidance mode")
                        c["sampler"] = gr.Dropdown(list(SAMPLERS), value=defaults["sampler"], label="sampler")
                    c["compare"] = gr.CheckboxGroup(GUIDANCE_CHOICES, value=[], elem_id="compare-modes",
                                                    label="compare: also run these modes (same seed, same noise; "
                                                          "one colour scale)")
                    with gr.Row():
                        c["t_start"] = gr.Number(defaults["t_start"], precision=0, minimum=0,
                                                 label="t_start (0 = pure noise at T)")
                        c["seed"] = gr.Number(defaults["seed"], precision=0, minimum=0, label="seed")
                    with gr.Row():
                        c["features"] = gr.Dropdown(feature_choices, value=defaults["features"], label="feature space",
                                                    elem_id="features", info="fused (CIELAB + texture + RGB difference, the default), lab, texture, unet, rgb, rgbdiff and ssim always run here")
                        c["upsample"] = gr.Dropdown(["bilateral", "bilinear"], value=defaults["upsample"],
                                                    label="upsampler (bilateral: parameter-free, not FeatUp)")
                    with gr.Row():
                        c["segments"] = gr.Checkbox(defaults["segments"], label="segments (superpixel mean)")
                        c["record"] = gr.Checkbox(False, label="Rerun recording", elem_id="record")
                    with gr.Accordion("more settings", open=False):
                        with gr.Row():
                            c["eta"] = gr.Slider(0.0, 1.0, value=defaults["eta"], step=0.05, label="DDIM eta")
                            c["robust_scale"] = gr.Number(defaults["robust_scale"], minimum=0, maximum=10,
                                                          label="robust similarity scale c ([-1, 1] units; 0: the "
                                                                "paper's squared difference)")
                            c["evaluate_at"] = gr.Dropdown(list(EVALUATION_POINTS), value=defaults["evaluate_at"],
                                                           label="guidance evaluated at")
                        c["embedding"] = gr.Dropdown(["tsne", "pca", "none"], value=defaults["embedding"],
                                                     label="feature view")
                    with gr.Accordion("model", open=False, visible=allow_model_paths):
                        c["source"] = gr.Radio(list(SOURCES), value="built-in default", label="model")
                        c["model_path"] = gr.Textbox("", label="path (diffusers/anomsynth folder or model-N.pt)")
                        with gr.Row():
                            c["ddpm_dim"] = gr.Number(64, precision=0, label="Unet dim")
                            c["ddpm_mults"] = gr.Textbox("1,2,4,8", label="dim_mults")
                            c["ddpm_timesteps"] = gr.Number(1000, precision=0, label="timesteps")
                        with gr.Row():
                            c["ddpm_objective"] = gr.Dropdown(["pred_v", "pred_noise", "pred_x0"], value="pred_v",
                                                              label="objective")
                            c["ddpm_schedule"] = gr.Dropdown(["sigmoid", "cosine", "linear"], value="sigmoid",
                                                             label="beta schedule")
                            c["ddpm_size"] = gr.Textbox("152x240", label="image size HxW")
                with gr.Column(scale=2):
                    c["status"] = gr.Markdown("Pick an example or upload an image, then press **Run**.",
                                              elem_id="status")
                    with gr.Column(visible=False) as c["live"]:
                        with gr.Row():
                            c["x_t"] = _image("x_t", "live-xt", 140)
                            c["mu0"] = _image("mu0(x_t)", "live-mu0", 140)
                            c["grad"] = _image("|g|", "live-grad", 140)
                        c["scrub"] = gr.Slider(1, 2, value=1, step=1, label="step (scrub through the last run)",
                                               visible=False, elem_id="scrub")
                        c["scrub_caption"] = _caption(CAPTIONS["live"])
                    with gr.Column(visible=False) as c["results"]:
                        with gr.Row():
                            with gr.Column(min_width=240):
                                c["anomaly"] = _image("anomaly map", "panel-anomaly", 250)
                                c["anomaly_bar"] = gr.Image(show_label=False, elem_id="anomaly-bar", height=62,
                                                            interactive=False, container=False, format="png",
                                                            buttons=[])
                                _caption(CAPTIONS["anomaly"])
                            with gr.Column(min_width=240):
                                c["mask"] = _image("thresholded map", "panel-mask", 250)
                                c["threshold"] = gr.Slider(0.0, 1.0, value=0.5, step=0.001, elem_id="threshold",
                                                           label="threshold (anomaly score)")
                                c["scores"] = gr.Markdown(elem_id="scores")
                                _caption(CAPTIONS["mask"])
                            with gr.Column(min_width=240):
                                c["inpainted"] = _image("the flagged pixels inpainted", "panel-inpainted", 250)
                                inpaint_button = gr.Button("Inpaint the flagged pixels", elem_id="inpaint-button",
                                                           size="sm")
                                c["inpaint_status"] = gr.Markdown(elem_id="inpaint-status")
                                _caption(CAPTIONS["inpainted"])
                        with gr.Row():
                            pin_button = gr.Button("Pin this result (compare it with the next run)",
                                                   elem_id="pin-button", size="sm")
                            clear_button = gr.Button("Clear pins", size="sm")
                            c["pins"] = gr.Markdown("nothing pinned", elem_id="pins")
                        c["comparison"] = gr.Image(label="comparison: one colour scale, one threshold",
                                                   elem_id="comparison", visible=False, interactive=False,
                                                   format="png")
                        with gr.Row():
                            with gr.Column(scale=1, min_width=200):
                                perfect_button = gr.Button("Compare with a perfect edit (examples)",
                                                           elem_id="perfect-button", size="sm")
                                c["perfect_status"] = gr.Markdown(elem_id="perfect-status")
                                _caption(CAPTIONS["perfect"])
                            with gr.Column(scale=3, min_width=400):
                                c["perfect"] = _image("clean twin | map given it | map given the model's edit",
                                                      "panel-perfect", 200)
                        with gr.Row():
                            for key, label in (("input", "input"), ("edited", "edited"), ("tsne", "feature view")):
                                with gr.Column(min_width=160):
                                    c[key] = _image(label, f"panel-{key}", 180)
                                    _caption(CAPTIONS[key].format(size=size_text))
                        with gr.Row():
                            with gr.Column(min_width=200):
                                c["rgb"] = _image("RGB difference", "panel-rgb", 180)
                                c["rgb_bar"] = gr.Image(show_label=False, height=62, interactive=False,
                                                        container=False, format="png", buttons=[])
                                _caption(CAPTIONS["rgb"])
                            with gr.Column(min_width=200):
                                c["segment_view"] = _image("segments", "panel-segments", 180)
                                _caption(CAPTIONS["segments"])
                        with gr.Row():
                            c["download"] = gr.File(label="download all (.zip: images, .npy maps, settings.json, "
                                                          "command.txt)", elem_id="download")
                            c["rrd"] = gr.File(label="Rerun recording (.rrd)", elem_id="rrd-file")
                        c["command"] = gr.Markdown(elem_id="command")
                    c["viewer"] = _rerun_viewer()

        with gr.Tab("Teaching: 1-D Gaussian"):
            _teaching_tab(demo)

        inputs = [c[name] for name in INPUT_NAMES] + [c["state"]]
        outputs = [c[name] for name in OUTPUT_NAMES if c.get(name) is not None]

        def named(updates: dict) -> dict:
            return {c[k]: v for k, v in updates.items() if c.get(k) is not None}

        def run(*values, progress=gr.Progress()):
            by_name = dict(zip(INPUT_NAMES, values[:-1]))
            for update in handlers.run(pool, device, ground_truths, stream_every, by_name, values[-1], progress):
                yield named(update)

        # preprocess=False: the function sees the raw upload payload and checks it itself, so a bad
        # file gets the library's one-line message instead of a generic processing error.
        run_button.click(run, inputs, outputs, api_name="detect", preprocess=False, concurrency_id="detect",
                         concurrency_limit=concurrency, show_progress_on=[c["status"]])
        c["stop"].click(handlers.stop_run, [c["state"]], None, api_name="stop", queue=False)
        c["image"].upload(lambda v: named(handlers.check_upload(v)), [c["image"]], [c["status"]], preprocess=False,
                          api_visibility="private")
        c["threshold"].change(lambda t, s: named(handlers.threshold_outputs(t, s)), [c["threshold"], c["state"]],
                              [c["mask"], c["scores"], c["comparison"]], trigger_mode="always_last",
                              api_name="threshold")
        c["scrub"].change(lambda k, s: named(handlers.scrub_outputs(k, s)), [c["scrub"], c["state"]],
                          [c["x_t"], c["mu0"], c["grad"], c["scrub_caption"]], trigger_mode="always_last",
                          api_visibility="private")
        inpaint_button.click(lambda s: named(handlers.inpaint_flagged(pool, s)), [c["state"]],
                             [c["inpainted"], c["inpaint_status"]], api_name="inpaint", concurrency_id="detect",
                             concurrency_limit=concurrency)
        perfect_button.click(lambda s: named(handlers.perfect_edit(pool, device, twins, s)), [c["state"]],
                             [c["perfect"], c["perfect_status"]], api_name="perfect_edit", concurrency_id="detect",
                             concurrency_limit=concurrency)
        pin_outputs = [c["mask"], c["scores"], c["comparison"], c["pins"]]
        pin_button.click(lambda s: named(handlers.pin(s)), [c["state"]], pin_outputs, api_name="pin")
        clear_button.click(lambda s: named(handlers.clear_pins(s)), [c["state"]], pin_outputs, api_visibility="private")

        def check_features(name):
            if name in unavailable:
                message = f"the {name} feature space cannot run here: {unavailable[name]}; choose unet, rgb or ssim"
                gr.Warning(message)
                return {c["status"]: f"⚠ {message}"}
            return {}

        c["features"].change(check_features, [c["features"]], [c["status"]], api_visibility="private")
        if gallery is not None:
            paths = [str(e.image_path) for e in examples]

            def pick(evt: gr.SelectData):
                return paths[evt.index]

            gallery.select(pick, None, [c["image"]], api_visibility="private").then(
                run, inputs, outputs, preprocess=False, concurrency_id="detect", concurrency_limit=concurrency,
                api_visibility="private", show_progress_on=[c["status"]])

    demo.queue(default_concurrency_limit=concurrency, max_size=64)
    demo.pool = pool  # for tests and benchmarks
    demo.launch_kwargs = {"css": CSS, "run_history": False, "footer_links": ["api", "gradio"]}
    return demo


def _rerun_viewer():
    try:
        from gradio_rerun import Rerun
    except ImportError:  # the app works without the viewer; the .rrd download stays
        log.warning("gradio_rerun is not installed; the embedded Rerun viewer is off")
        return None
    return Rerun(label="Rerun recording", height=480, visible=False,
                 elem_id="rerun-viewer", panel_states={"blueprint": "collapsed", "selection": "collapsed"})


TEACHING_INTRO = """### Guidance on a 1-D Gaussian, against the exact answer
The prior is q(x) = N(m, s²) and the denoiser is its closed form, so the only error left is the
guidance's. Every mode runs with the same noise; the red curve is the exact target
q(x)·exp(−λ(x−y)²) and `ideal` the exact guidance (closed form, only possible here). Change
anything: the plot and the table update."""


def _teaching_tab(demo: gr.Blocks):
    from anomsynth.ui.teaching import EXPLANATION, toy_comparison

    gr.Markdown(TEACHING_INTRO)
    with gr.Row():
        with gr.Column(scale=1, min_width=280):
            lam = gr.Slider(0.0, 20.0, value=2.0, step=0.1, label="λ (guidance strength)", elem_id="toy-lam")
            prior_mean = gr.Number(0.5, label="prior mean m")
            prior_std = gr.Number(0.3, label="prior std s", minimum=0.01)
            y = gr.Number(-0.5, label="input y")
            sampler = gr.Dropdown(list(SAMPLERS), value="ddim", label="sampler")
            steps = gr.Slider(10, 1000, value=50, step=10, label="steps")
            samples = gr.Slider(200, 5000, value=1000, step=100, label="samples per mode")
            gr.Markdown(EXPLANATION)
        with gr.Column(scale=3):
            plot = gr.Plot(label="all modes vs the exact target; |g| against t", elem_id="toy-plot", show_label=False)
            table = gr.Markdown(elem_id="toy-table")

    controls = [lam, prior_mean, prior_std, y, sampler, steps, samples]

    def sample(lam, prior_mean, prior_std, y, sampler, steps, samples):
        try:
            fig, text, _ = toy_comparison(float(lam), float(prior_mean), float(prior_std), float(y), str(sampler),
                                          int(steps), int(samples))
        except (AnomsynthError, TypeError, ValueError) as error:
            gr.Warning(str(error))
            return gr.skip(), f"⚠ {error}"
        return fig, text

    for control in controls:  # every change redraws; a burst of changes runs only the last one
        control.change(sample, controls, [plot, table], trigger_mode="always_last", api_visibility="private",
              concurrency_id="toy")
    demo.load(sample, controls, [plot, table], api_name="toy")


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    demo = build_app()
    demo.launch(server_name=os.environ.get("GRADIO_SERVER_NAME", "127.0.0.1"),
                server_port=int(os.environ.get("GRADIO_SERVER_PORT", "7860")), show_error=True,
                **demo.launch_kwargs)


if __name__ == "__main__":
    main()
