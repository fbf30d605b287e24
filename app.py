"""anomsynth: anomaly detection by diffusion-guided synthesis, as an interactive Gradio app.

``python app.py`` serves it on http://127.0.0.1:7860 (Hugging Face Spaces runs this file too).
Upload an image (or click an example); the default model edits it toward its training
distribution with similarity-guided reverse diffusion while x_t and mu0(x_t) stream into the page,
then the analysis shows where the edit changed the image: the anomaly map.

Environment: ``ANOMSYNTH_MODEL`` (what "built-in default" loads; default ``default``),
``ANOMSYNTH_DEVICE`` (auto | cpu | cuda), ``ANOMSYNTH_CONCURRENCY`` (requests run at once;
default 1 on CPU, 2 on a GPU), ``ANOMSYNTH_ALLOW_MODEL_PATHS`` (0 refuses user-given model paths),
``GRADIO_SERVER_NAME`` / ``GRADIO_SERVER_PORT``. The app is a thin layer: everything it computes
comes from :class:`anomsynth.pipeline.Detector` via :mod:`anomsynth.ui.service`.
"""

from __future__ import annotations

import logging
import os
import tempfile
import threading
import traceback
from pathlib import Path

os.environ.setdefault("GRADIO_ANALYTICS_ENABLED", "False")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import gradio as gr  # noqa: E402
import numpy as np  # noqa: E402

from anomsynth.diffusion.guidance import GUIDANCE_MODES  # noqa: E402
from anomsynth.diffusion.sampler import EVALUATION_POINTS, SAMPLERS  # noqa: E402
from anomsynth.errors import AnomsynthError  # noqa: E402
from anomsynth.pipeline import Detector  # noqa: E402
from anomsynth.ui import service  # noqa: E402
from anomsynth.ui.service import (SOURCES, ModelChoice, ModelPool, Outcome, RunSettings,  # noqa: E402
                                  detector_config, parse_ddpm_settings, prepare_input, result_panels,
                                  stream_detection, summary_markdown)

log = logging.getLogger("anomsynth.app")
ROOT = Path(__file__).resolve().parent
EXAMPLES_DIR = ROOT / "assets" / "examples"
GUIDANCE_CHOICES = [m for m in GUIDANCE_MODES if m != "ideal"]
FEATURE_CHOICES = ["unet", "rgb", "ssim", "maskclip", "clip", "dino", "dinov2", "vit", "resnet"]

INTRO = """# anomsynth — anomalies by synthesis
Upload an off-road image. A diffusion model trained on anomaly-free scenes **edits** it with
similarity-guided reverse diffusion (reverse timestep matching): in-distribution pixels stay,
out-of-distribution objects are replaced. Where the edit changed the image — compared in a feature
space, averaged over segments — is the **anomaly map**. x_t and the predicted clean image
mu0(x_t) stream in while the sampler runs."""


CSS = "#live-xt img, #live-mu0 img { image-rendering: pixelated; width: 100%; height: 100%; object-fit: contain; }"


def _run_dir() -> Path:
    return Path(tempfile.mkdtemp(prefix="anomsynth-run-"))


def build_app(model: str | Path | None = None, device: str | None = None, concurrency: int | None = None,
              examples_dir: str | Path | None = EXAMPLES_DIR, allow_model_paths: bool | None = None,
              stream_every: float = 1.0, preload: bool = True) -> gr.Blocks:
    """The app as a ``gr.Blocks`` with its queue configured (launch it yourself).

    ``model``: what "built-in default" loads (default ``$ANOMSYNTH_MODEL`` or ``"default"``);
    ``device``: auto | cpu | cuda; ``concurrency``: requests computed at once (others wait in the
    queue); ``stream_every``: seconds between streamed x_t/mu0 frames (sent at the model's
    resolution and scaled up by the browser: encoding frames in the server costs sampler time).
    """
    model = str(model or os.environ.get("ANOMSYNTH_MODEL", "default"))
    device = device or os.environ.get("ANOMSYNTH_DEVICE", "auto")
    device = service.auto_device() if device == "auto" else device
    if concurrency is None:
        concurrency = int(os.environ.get("ANOMSYNTH_CONCURRENCY", "2" if device.startswith("cuda") else "1"))
    if allow_model_paths is None:
        allow_model_paths = service.env_flag("ANOMSYNTH_ALLOW_MODEL_PATHS", True)
    pool = ModelPool(model, device, allow_paths=allow_model_paths)
    startup_note = ""
    if preload:
        try:
            pool.preload()
        except AnomsynthError as error:  # the app still starts; runs with this model report it
            startup_note = f"⚠ {error}"
            log.warning("built-in model not loaded: %s", error)

    defaults = RunSettings()  # the library's defaults
    with gr.Blocks(title="anomsynth — anomalies by synthesis") as demo:
        state = gr.State({})
        gr.Markdown(INTRO)
        if startup_note:
            gr.Markdown(startup_note)
        with gr.Tab("Detect anomalies"):
            with gr.Row():
                with gr.Column(scale=1, min_width=320):
                    image = gr.Image(label="image", type="filepath", image_mode=None,
                                     sources=["upload", "webcam", "clipboard"], elem_id="input-image", height=260)
                    with gr.Row():
                        run_button = gr.Button("Run", variant="primary", elem_id="run-button")
                        stop_button = gr.Button("Stop", variant="stop", elem_id="stop-button")
                    strength = gr.Slider(2.0, 6.0, value=defaults.strength_log10, step=0.1, elem_id="strength",
                                         label="guidance strength, log10 (authors' scale: 4 = 1e4, 4.5 ≈ 3e4)")
                    steps = gr.Slider(1, 1000, value=defaults.steps, step=1, label="reverse steps", elem_id="steps")
                    with gr.Row():
                        guidance = gr.Dropdown(GUIDANCE_CHOICES, value=defaults.guidance, label="guidance mode")
                        sampler = gr.Dropdown(list(SAMPLERS), value=defaults.sampler, label="sampler")
                    with gr.Row():
                        t_start = gr.Number(defaults.t_start, precision=0, minimum=0, label="t_start (0 = pure noise at T)")
                        seed = gr.Number(defaults.seed, precision=0, minimum=0, label="seed")
                    with gr.Row():
                        features = gr.Dropdown(FEATURE_CHOICES, value=defaults.features, label="feature space",
                                               info="unet works offline; CLIP/DINO need cached weights")
                        upsample = gr.Dropdown(["jbu", "bilinear"], value=defaults.upsample, label="upsampler")
                    with gr.Row():
                        segments = gr.Checkbox(defaults.segments, label="segments (superpixel mean)")
                        record = gr.Checkbox(False, label="Rerun recording", elem_id="record")
                    with gr.Accordion("more settings", open=False):
                        with gr.Row():
                            eta = gr.Slider(0.0, 1.0, value=defaults.eta, step=0.05, label="DDIM eta")
                            evaluate_at = gr.Dropdown(list(EVALUATION_POINTS), value=defaults.evaluate_at,
                                                      label="guidance evaluated at")
                        embedding = gr.Dropdown(["tsne", "pca", "none"], value=defaults.embedding, label="feature view")
                    with gr.Accordion("model", open=False):
                        source = gr.Radio(list(SOURCES), value="built-in default", label="model")
                        model_path = gr.Textbox("", label="path (diffusers/anomsynth folder or model-N.pt)",
                                                placeholder="/path/to/model")
                        with gr.Row():
                            ddpm_dim = gr.Number(64, precision=0, label="Unet dim")
                            ddpm_mults = gr.Textbox("1,2,4,8", label="dim_mults")
                            ddpm_timesteps = gr.Number(1000, precision=0, label="timesteps")
                        with gr.Row():
                            ddpm_objective = gr.Dropdown(["pred_v", "pred_noise", "pred_x0"], value="pred_v",
                                                         label="objective")
                            ddpm_schedule = gr.Dropdown(["sigmoid", "cosine", "linear"], value="sigmoid",
                                                        label="beta schedule")
                            ddpm_size = gr.Textbox("152x240", label="image size HxW")
                with gr.Column(scale=2):
                    status = gr.Markdown("Upload an image and press **Run**.", elem_id="status")
                    with gr.Row():
                        live_xt = gr.Image(label="x_t (streamed)", elem_id="live-xt", height=200, interactive=False, format="png")
                        live_mu0 = gr.Image(label="mu0(x_t) (streamed)", elem_id="live-mu0", height=200,
                                            interactive=False, format="png")
                    with gr.Row():
                        input_panel = gr.Image(label="input", elem_id="panel-input", height=240, interactive=False, format="png")
                        edited_panel = gr.Image(label="edited", elem_id="panel-edited", height=240, interactive=False, format="png")
                    with gr.Row():
                        tsne_panel = gr.Image(label="feature view (t-SNE): input | edited", elem_id="panel-tsne",
                                              height=240, interactive=False, format="png")
                        anomaly_panel = gr.Image(label="anomaly map", elem_id="panel-anomaly", height=240,
                                                 interactive=False, format="png")
                    with gr.Row():
                        overlay_panel = gr.Image(label="anomaly overlay", elem_id="panel-overlay", height=240,
                                                 interactive=False, format="png")
                        rgb_panel = gr.Image(label="RGB difference (for contrast)", elem_id="panel-rgb", height=240,
                                             interactive=False, format="png")
                        segments_panel = gr.Image(label="segments", elem_id="panel-segments", height=240,
                                                  interactive=False, format="png")
                    with gr.Row():
                        anomaly_file = gr.File(label="anomaly map (.npy, float32 H×W)", elem_id="anomaly-file")
                        rrd_file = gr.File(label="Rerun recording (.rrd)", elem_id="rrd-file")
                    viewer = _rerun_viewer()

            if examples_dir and Path(examples_dir).is_dir():
                paths = sorted(str(p) for p in Path(examples_dir).glob("*.png"))
                if paths:
                    examples = gr.Examples(paths, inputs=[image], label="examples (world scenes with anomalies; "
                                           "click one to run it)", examples_per_page=8)
                else:
                    examples = None
            else:
                examples = None

        with gr.Tab("Teaching: 1-D Gaussian"):
            _teaching_tab()

        inputs = [image, strength, steps, guidance, sampler, t_start, seed, features, upsample, segments, record,
                  eta, evaluate_at, embedding, source, model_path, ddpm_dim, ddpm_mults, ddpm_objective,
                  ddpm_schedule, ddpm_timesteps, ddpm_size, state]
        outputs = [status, live_xt, live_mu0, input_panel, edited_panel, tsne_panel, anomaly_panel, overlay_panel,
                   rgb_panel, segments_panel, anomaly_file, rrd_file] + ([viewer] if viewer is not None else [])
        names = ["status", "x_t", "mu0", "input", "edited", "tsne", "anomaly", "overlay", "rgb_difference",
                 "segments", "anomaly_file", "rrd_file", "viewer"]
        by_name = dict(zip(names, outputs))

        def run(*values, progress=gr.Progress()):
            yield from _run_request(pool, device, by_name, stream_every, values, progress)

        # preprocess=False: the function sees the raw upload payload and checks it itself, so a bad
        # file gets the library's one-line message instead of a generic processing error.
        run_button.click(run, inputs, outputs, api_name="detect", preprocess=False, concurrency_id="detect",
                         concurrency_limit=concurrency)
        if examples is not None:
            examples.load_input_event.then(run, inputs, outputs, preprocess=False, concurrency_id="detect",
                                           concurrency_limit=concurrency, api_visibility="private")
        stop_button.click(_stop, [state], None, api_name="stop", queue=False)

    demo.queue(default_concurrency_limit=concurrency, max_size=64)
    demo.pool = pool  # for tests and benchmarks
    demo.launch_css = CSS  # gradio 6 takes css at launch()
    return demo


def _rerun_viewer():
    try:
        from gradio_rerun import Rerun
    except ImportError:  # the app works without the viewer; the .rrd download stays
        log.warning("gradio_rerun is not installed; the embedded Rerun viewer is off")
        return None
    return Rerun(label="Rerun recording", height=480, visible=False,
                 elem_id="rerun-viewer", panel_states={"blueprint": "collapsed", "selection": "collapsed"})


def _stop(state: dict):
    event = state.get("stop") if isinstance(state, dict) else None
    if event is not None:
        event.set()
        gr.Info("stopping after the current step")


def _run_request(pool: ModelPool, device: str, out: dict, stream_every: float, values, progress):
    (image, strength, steps, guidance, sampler, t_start, seed, features, upsample, segments, record, eta,
     evaluate_at, embedding, source, model_path, ddpm_dim, ddpm_mults, ddpm_objective, ddpm_schedule,
     ddpm_timesteps, ddpm_size, state) = values
    stop = threading.Event()
    if isinstance(state, dict):
        state["stop"] = stop
    recorder = None
    try:
        settings = RunSettings(strength_log10=strength, steps=steps, guidance=guidance, sampler=sampler,
                               t_start=t_start or 0, seed=seed or 0, eta=eta, evaluate_at=evaluate_at,
                               features=features, upsample=upsample, segments=bool(segments), embedding=embedding)
        config = detector_config(settings, device=device)
        kind = SOURCES.get(source, "default")
        ddpm = (parse_ddpm_settings(ddpm_dim, ddpm_mults, ddpm_objective, ddpm_schedule, ddpm_timesteps, ddpm_size)
                if kind == "ddpm-pytorch" else None)
        choice = ModelChoice(kind, model_path or "", ddpm)
        tensor, notes = prepare_input(image)
        for note in notes:
            gr.Warning(note)
        from anomsynth.viz import to_uint8

        first = {key: None for key in out if key != "status"}
        first.update(input=to_uint8(tensor), status="loading the model …")
        if "viewer" in out:  # the embedded viewer shows only when this run records
            first["viewer"] = gr.update(value=None, visible=bool(record))
        yield {out[k]: v for k, v in first.items()}
        run_dir = _run_dir()
        if record:
            from anomsynth.recording import StepRecorder

            recorder = StepRecorder(run_dir / "steps.rrd", application="anomsynth-app")
        with pool.lease(choice) as denoiser:
            detector = Detector(config, denoiser=denoiser)
            outcome = None
            for item in stream_detection(detector, tensor, config.edit.seed, stop, recorder, every_s=stream_every,
                                         live_scale=1):
                if isinstance(item, Outcome):
                    outcome = item
                    break
                progress((item.step, item.total), desc=f"step {item.step}/{item.total} (t = {item.t})")
                yield {out["x_t"]: item.x_t, out["mu0"]: item.mu0,
                       out["status"]: f"sampling: step {item.step}/{item.total}, t = {item.t}, "
                                      f"|g| = {item.grad_norm:.3g}, {item.elapsed:.1f} s"}
        detection = outcome.detection
        if detection.stopped:
            gr.Warning(f"stopped after {outcome.steps_done} steps; the result uses the last mu0 estimate")
        panels = result_panels(detection)
        np.save(run_dir / "anomaly.npy", detection.anomaly.astype(np.float32))
        result = {out["status"]: summary_markdown(outcome, config, device, notes),
                  out["anomaly_file"]: str(run_dir / "anomaly.npy")}
        for key in ("input", "edited", "tsne", "anomaly", "overlay", "rgb_difference", "segments"):
            result[out[key]] = panels.get(key)
        if recorder is not None:
            batch = detection.edited_model[None]
            from anomsynth.imageio import resize

            recorder.log_images(inputs=resize(detection.input, tuple(batch.shape[-2:]))[None], edited=batch)
            recorder.log_maps(anomaly=detection.anomaly, rgbdiff=detection.analysis.rgb_difference,
                              segments=detection.analysis.segment_ids, image=detection.input)
            path = str(recorder.close())
            result[out["rrd_file"]] = path
            if "viewer" in out:
                result[out["viewer"]] = gr.update(value=path, visible=True)
        yield result
    except AnomsynthError as error:
        raise gr.Error(str(error), print_exception=False) from None
    except gr.Error:
        raise
    except Exception as error:  # a bug: keep the server alive, tell the user, log the traceback
        log.error("run failed:\n%s", traceback.format_exc())
        raise gr.Error(f"internal error ({type(error).__name__}: {str(error).splitlines()[0][:200] if str(error) else ''}); "
                       "see the server log", print_exception=False) from None
    finally:
        stop.set()
        if recorder is not None:
            recorder.close()


def _teaching_tab():
    from anomsynth.ui.teaching import toy_figure

    gr.Markdown("""### Guided sampling of a 1-D Gaussian, exactly
The prior is q(x) = N(m, s²) and the denoiser is its closed form, so the only error left is the
guidance's. The red curve is the true target q(x)·exp(-λ(x-y)²); `ideal` is the exact guidance
(closed form, only possible here). The approximations — `reverse` (the paper's reverse timestep
matching), `reverse-approx`, `forward`, `mismatched` — miss it by different amounts; note also the
size of the guidance at t = T, which the paper argues should be ≈ 0. Pick a mode and λ and compare.""")
    with gr.Row():
        with gr.Column(scale=1, min_width=280):
            mode = gr.Dropdown(list(GUIDANCE_MODES), value="reverse", label="guidance mode")
            lam = gr.Slider(0.0, 20.0, value=2.0, step=0.1, label="λ (guidance strength)")
            prior_mean = gr.Number(0.0, label="prior mean m")
            prior_std = gr.Number(0.5, label="prior std s")
            y = gr.Number(1.5, label="input y")
            sampler = gr.Dropdown(list(SAMPLERS), value="ddpm", label="sampler")
            steps = gr.Slider(10, 1000, value=1000, step=10, label="steps")
            samples = gr.Slider(200, 20000, value=2000, step=100, label="samples")
            go = gr.Button("Sample", variant="primary", elem_id="toy-button")
        with gr.Column(scale=2):
            plot = gr.Plot(label="samples vs prior vs true target", elem_id="toy-plot")
            table = gr.Markdown()

    def sample(mode, lam, prior_mean, prior_std, y, sampler, steps, samples):
        try:
            fig, text, _ = toy_figure(mode, lam, prior_mean, prior_std, y, int(samples), sampler, int(steps))
        except AnomsynthError as error:
            raise gr.Error(str(error), print_exception=False) from None
        return fig, text

    go.click(sample, [mode, lam, prior_mean, prior_std, y, sampler, steps, samples], [plot, table], api_name="toy")


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    demo = build_app()
    demo.launch(server_name=os.environ.get("GRADIO_SERVER_NAME", "127.0.0.1"),
                server_port=int(os.environ.get("GRADIO_SERVER_PORT", "7860")), show_error=True, css=CSS)


if __name__ == "__main__":
    main()
