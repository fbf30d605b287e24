"""The app's page: :func:`build_app` lays out the Detect and Teaching tabs and wires each event
to its handler (:mod:`~anomsynth.ui.run_events`, :mod:`~anomsynth.ui.views`,
:mod:`~anomsynth.ui.followups`, :mod:`~anomsynth.ui.feedback`).

Inputs and outputs are addressed by name: the API endpoint /detect takes :data:`INPUT_NAMES` in
this order and returns :data:`API_OUTPUT_NAMES`.
"""

from __future__ import annotations

import logging
import os
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import gradio as gr

from anomsynth.domain import DomainCalibration, check_domain, load_domain_calibration, model_directory
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import load_image
from anomsynth.ui import feedback, followups, memory, run_events, views
from anomsynth.ui.controls import (
    OFFLINE_FEATURES,
    SETTING_NAMES,
    default_values,
    feature_availability,
    preset_values,
)
from anomsynth.ui.examples import ground_truth_table, image_key, load_examples, twin_table
from anomsynth.ui.followups import PerfectEdits
from anomsynth.ui.layout import (
    CSS,
    INTRO,
    configuration_controls,
    edit_controls,
    input_controls,
    model_controls,
    results_column,
)
from anomsynth.ui.model_pool import ModelChoice, ModelPool, auto_device, env_flag
from anomsynth.ui.paper_mode import PAPER_EDIT, PaperMode, PaperNetworks, paper_mode
from anomsynth.ui.pictures import PictureFiles, as_files
from anomsynth.ui.session import Session
from anomsynth.ui.teaching_tab import teaching2d_tab, teaching_tab
from anomsynth.viz import to_uint8

log = logging.getLogger("anomsynth.app")
SESSIONS = 64  # browser sessions whose last results the server keeps
SESSION_TTL_S = 3600  # and for how long after their last run
MAX_DOMAIN_REPORTS = 256  # the banners' verdicts kept for the runs that follow them
# The page talks to its own server only: the embedded Rerun viewer (gradio_rerun 0.39) asks
# api.github.com for Rerun's latest release and has no switch for it; this policy blocks that
# request (and any other to a foreign host) in the visitor's browser before it is sent.
HEAD = """<meta http-equiv="Content-Security-Policy" content="connect-src 'self' data: blob:">"""
EXAMPLES_DIR = Path(__file__).resolve().parents[2] / "assets" / "examples"

INPUT_NAMES = ("image", *SETTING_NAMES, "compare", "record", "source", "model_path", "ddpm_dim", "ddpm_mults",
               "ddpm_objective", "ddpm_schedule", "ddpm_timesteps", "ddpm_size", "configuration")
OUTPUT_NAMES = ("status", "stop", "live", "results", "x_t", "mu0", "grad", "scrub", "scrub_caption", "input", "edited",
                "tsne", "anomaly", "anomaly_bar", "threshold", "mask", "scores", "comparison", "rgb", "rgb_bar",
                "segment_view", "download", "command", "rrd", "viewer", "inpainted", "inpaint_status", "perfect",
                "perfect_status", "uncertainty_box", "uncertainty", "uncertainty_bar", "domain_notice", "state")
PAGE_ONLY = ("stop", "live", "results", "uncertainty_box", "state")
# what /detect returns: the outputs without the page-only ones
API_OUTPUT_NAMES = tuple(n for n in OUTPUT_NAMES if n not in PAGE_ONLY)


@dataclass
class Server:
    """What the handlers share, built once per process: the model pool, the examples' tables."""

    pool: ModelPool
    device: str
    concurrency: int
    stream_every: float
    allow_model_paths: bool
    examples: list = field(default_factory=list)
    ground_truths: dict = field(default_factory=dict)
    twins: dict = field(default_factory=dict)
    unavailable: dict = field(default_factory=dict)  # {feature space: why it cannot run here}
    startup_note: str = ""
    model_size: tuple | None = None
    perfect: PerfectEdits | None = None  # the examples' perfect edits, shared by every session
    pictures: PictureFiles = field(default_factory=PictureFiles)  # the pictures the page is sent, as files
    paper: PaperMode = field(default_factory=lambda: PaperMode(False, missing=("its weights",)))  # paper_mode.py
    paper_networks: PaperNetworks = field(default_factory=PaperNetworks)  # its analysis networks, loaded once
    domain: DomainCalibration | None = None  # the served model's domain.json (the built-in one has one)
    domain_reports: OrderedDict = field(default_factory=OrderedDict)  # image key -> the banner's DomainReport
    trimmer: memory.IdleTrimmer | None = None  # hands freed memory back once no run has held a model for 30 s

    def domain_banner(self, image, configuration: str | None = None):
        """The banner for ``image`` (3, H, W) before Run: the served model's domain check; hidden
        where the model has no calibration or the paper's configuration is chosen. The verdict is
        kept for the run of the same image (:meth:`known_domain`): it is not computed twice."""
        if self.domain is None or (self.paper.ready and configuration == self.paper.label):
            return feedback.domain_banner(None)
        with self.pool.lease(ModelChoice()) as denoiser:
            if not self.domain.applies_to(denoiser):
                return feedback.domain_banner(None)
            report = check_domain(image, denoiser, self.domain)
        self.domain_reports[image_key(to_uint8(image))] = report
        while len(self.domain_reports) > MAX_DOMAIN_REPORTS:
            self.domain_reports.popitem(last=False)
        return feedback.domain_banner(report, self.paper)

    def known_domain(self, key: str):
        """The built-in model's verdict on the image with this key (:func:`image_key`) if the
        banner computed it, else None."""
        return self.domain_reports.get(key)


LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1", "")


def is_public() -> bool:
    """Whether strangers can reach the page: on a Hugging Face Space (``SPACE_ID`` is set) or
    when the server listens beyond localhost (``GRADIO_SERVER_NAME``, e.g. 0.0.0.0)."""
    return bool(os.environ.get("SPACE_ID")) or os.environ.get("GRADIO_SERVER_NAME", "127.0.0.1") not in LOCAL_HOSTS


def _stream_every(value) -> float:
    try:
        return float(value if value is not None else os.environ.get("ANOMSYNTH_STREAM_EVERY", "2"))
    except ValueError:
        value = os.environ.get("ANOMSYNTH_STREAM_EVERY")
        raise SystemExit(f"ANOMSYNTH_STREAM_EVERY must be a number of seconds, got {value!r}") from None


def make_server(model, device, concurrency, examples_dir, allow_model_paths, stream_every, preload) -> Server:
    """The arguments of :func:`build_app`, with the environment's defaults, -> a :class:`Server`."""
    model = str(model or os.environ.get("ANOMSYNTH_MODEL", "default"))
    device = device or os.environ.get("ANOMSYNTH_DEVICE", "auto")
    device = auto_device() if device == "auto" else device
    if concurrency is None:
        concurrency = int(os.environ.get("ANOMSYNTH_CONCURRENCY", "2" if device.startswith("cuda") else "1"))
    if allow_model_paths is None:  # off by default where the page is public; the operator may turn it on
        allow_model_paths = env_flag("ANOMSYNTH_ALLOW_MODEL_PATHS", not is_public())
    memory.limit_arenas()
    server = Server(ModelPool(model, device, allow_paths=allow_model_paths), device, concurrency,
                    _stream_every(stream_every), allow_model_paths)
    server.trimmer = memory.IdleTrimmer(server.pool)  # freed memory back to the system between visitors
    try:  # looks at $ANOMSYNTH_WEIGHTS and the caches (reads tensor shapes only)
        server.paper = paper_mode()
    except Exception as error:  # a broken weights folder must not stop the app from starting
        log.warning("the paper's configuration is off: %s", error)
    log.info("%s", server.paper.note)
    try:
        server.domain = load_domain_calibration(model_directory(model))
    except AnomsynthError as error:  # a broken domain.json: no banner, the app still starts
        log.warning("no domain check: %s", error)
    if preload:
        try:
            server.model_size = server.pool.preload().image_size
        except AnomsynthError as error:  # the app still starts; runs with this model report it
            server.startup_note = f"⚠ {error}"
            log.warning("built-in model not loaded: %s", error)
    if examples_dir and Path(examples_dir).is_dir():
        server.examples = load_examples(examples_dir)
    server.ground_truths, server.twins = ground_truth_table(server.examples), twin_table(server.examples)
    server.perfect = PerfectEdits(server.pool, device, server.examples)
    if preload and env_flag("ANOMSYNTH_WARM_PERFECT_EDITS", True):
        server.perfect.warm(default_values())  # in the background: the page does not wait for it
    return server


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
    server = make_server(model, device, concurrency, examples_dir, allow_model_paths, stream_every, preload)
    # delete_cache: output files older than an hour go, every 15 minutes (the disk stays bounded too)
    with gr.Blocks(title="anomsynth — anomalies by synthesis", delete_cache=(900, 3600)) as demo:
        c = detect_tab(server)
        with gr.Tab("Teaching: 1-D Gaussian"):
            teaching_tab(demo)
        with gr.Tab("Teaching: 2-D mixture"):
            teaching2d_tab(demo)
        wire_events(c, server)
    demo.queue(default_concurrency_limit=server.concurrency, max_size=64)
    demo.pool = server.pool  # for tests and benchmarks
    demo.server_state = server
    # at most SESSIONS sessions' results are held (the oldest go first), each a few MB
    demo.launch_kwargs = {"css": CSS, "head": HEAD, "run_history": False, "footer_links": ["api", "gradio"],
                          "state_session_capacity": SESSIONS}
    return demo


def _feature_choices() -> tuple[list, dict]:
    unavailable = {name: why for name, why in feature_availability().items() if why}
    choices = [(name if name not in unavailable else f"{name} — {unavailable[name]}", name)
               for name in feature_availability()]
    return choices, unavailable


def detect_tab(server: Server) -> dict:
    """The intro and the Detect tab; returns its components by name."""
    choices, server.unavailable = _feature_choices()
    size_text = "x".join(map(str, server.model_size)) if server.model_size else "its training size"
    c: dict = {"state": gr.State(Session(), time_to_live=SESSION_TTL_S)}
    gr.Markdown(INTRO)
    if server.startup_note:
        gr.Markdown(server.startup_note)
    with gr.Tab("Detect anomalies"):
        with gr.Row():
            with gr.Column(scale=1, min_width=340):
                input_controls(c, server.examples)
                configuration_controls(c, server.paper)
                edit_controls(c, default_values(), choices)
                model_controls(c, server.allow_model_paths)
            with gr.Column(scale=2):
                results_column(c, size_text)
    return c


CONFIGURED = (*PAPER_EDIT, "features", "upsample", "segments")


def configuration_outputs(value: str, paper: PaperMode) -> dict:
    """The controls a change of configuration sets: the paper's cheap edit settings (analysis
    controls greyed out: the paper's analysis is fixed; the model controls are ignored), or back to
    the built-in defaults."""
    on = paper.ready and value == paper.label
    defaults = default_values()
    out = {name: (PAPER_EDIT if on else defaults)[name] for name in PAPER_EDIT}
    out.update({name: gr.update(interactive=not on) for name in ("features", "upsample", "segments")})
    return out


def wire_events(c: dict, server: Server) -> None:
    """Every event of the Detect tab, to its handler."""
    inputs = [c[name] for name in INPUT_NAMES] + [c["state"]]
    outputs = [c[name] for name in OUTPUT_NAMES if c.get(name) is not None]
    pool, limit = server.pool, server.concurrency

    pictures = {name for name, component in c.items() if isinstance(component, gr.Image)}

    def named(updates: dict) -> dict:
        updates = as_files(updates, server.pictures, pictures)  # see anomsynth.ui.pictures: never rewritten
        return {c[k]: v for k, v in updates.items() if c.get(k) is not None}

    def run(*values, progress=gr.Progress()):  # noqa: B008 (Gradio's way)
        by_name = dict(zip(INPUT_NAMES, values[:-1]))
        for update in run_events.run(server, by_name, values[-1], progress):
            yield named(update)

    # preprocess=False: the function sees the raw upload payload and checks it itself, so a bad
    # file gets the library's one-line message instead of a generic processing error.
    c["run_button"].click(run, inputs, outputs, api_name="detect", preprocess=False, concurrency_id="detect",
                          concurrency_limit=limit, show_progress_on=[c["status"]])
    c["stop"].click(feedback.stop_run, [c["state"]], None, api_name="stop", queue=False)
    # the domain check's banner at upload, before Run (and hidden again when the image is cleared)
    c["image"].upload(lambda v, configuration: named(feedback.upload_outputs(
        v, lambda image: server.domain_banner(image, configuration))), [c["image"], c["configuration"]],
        [c["status"], c["domain_notice"]], preprocess=False, api_visibility="private")
    c["image"].clear(lambda: named({"domain_notice": feedback.domain_banner(None)}), None, [c["domain_notice"]],
                     api_visibility="private")
    c["threshold"].change(lambda t, s: named(views.threshold_outputs(t, s)), [c["threshold"], c["state"]],
                          [c["mask"], c["scores"], c["comparison"]], trigger_mode="always_last", api_name="threshold")
    c["scrub"].change(lambda k, s: named(views.scrub_outputs(k, s)), [c["scrub"], c["state"]],
                      [c["x_t"], c["mu0"], c["grad"], c["scrub_caption"]], trigger_mode="always_last",
                      api_visibility="private")
    c["inpaint_button"].click(lambda s: named(followups.inpaint_flagged(pool, s)), [c["state"]],
                              [c["inpainted"], c["inpaint_status"]], api_name="inpaint", concurrency_id="detect",
                              concurrency_limit=limit)
    # outside the queue: the analyses are computed by one shared background worker, so a click
    # only draws (or waits for that worker), never behind other visitors' runs
    c["perfect_button"].click(lambda s: named(followups.perfect_edit(server.perfect, s)), [c["state"]],
                              [c["perfect"], c["perfect_status"]], api_name="perfect_edit", queue=False)
    pin_outputs = [c["mask"], c["scores"], c["comparison"], c["pins"]]
    c["pin_button"].click(lambda s: named(views.pin(s)), [c["state"]], pin_outputs, api_name="pin")
    c["preset"].input(preset_values, [c["preset"]], [c["samples"], c["steps"]], api_visibility="private",
                      queue=False)
    c["clear_button"].click(lambda s: named(views.clear_pins(s)), [c["state"]], pin_outputs, api_visibility="private")

    def check_features(name):
        if name in server.unavailable:
            return named(feedback.warned("status", f"the {name} feature space cannot run here: "
                                                   f"{server.unavailable[name]}; choose "
                                                   f"{', '.join(OFFLINE_FEATURES[:-1])} or {OFFLINE_FEATURES[-1]}"))
        return {}

    c["configuration"].change(lambda v: named(configuration_outputs(v, server.paper)), [c["configuration"]],
                              [c[name] for name in CONFIGURED], api_visibility="private")
    c["features"].change(check_features, [c["features"]], [c["status"]], api_visibility="private")
    if c.get("gallery") is not None:
        paths = [str(e.image_path) for e in server.examples]

        def pick(configuration, evt: gr.SelectData):  # the example, and its verdict (the examples pass)
            path = paths[evt.index]
            return path, server.domain_banner(load_image(path), configuration)

        c["gallery"].select(pick, [c["configuration"]], [c["image"], c["domain_notice"]],
                            api_visibility="private").then(
            run, inputs, outputs, preprocess=False, concurrency_id="detect", concurrency_limit=limit,
            api_visibility="private", show_progress_on=[c["status"]])
