"""What the app does for one request, without Gradio: model pool, input checks, a streamed run.

The app (``app.py``) is a thin layer over this module and the library: settings come in as plain
values, :func:`detector_config` turns them into the library's :class:`DetectorConfig`,
:func:`prepare_input` loads and checks the image, :func:`stream_detection` runs
:meth:`Detector.detect` in a worker thread and yields :class:`Live` snapshots of x_t and mu0(x_t)
while it runs, then the :class:`~anomsynth.pipeline.Detection`.

Concurrency: a :class:`ModelPool` loads each model once and hands every running request its own
replica (a deep copy), so no module is ever used by two requests at the same time (the ``unet``
feature extractor registers forward hooks on the network; shared, two requests would read each
other's activations). Each request records to its own Rerun stream.
"""

from __future__ import annotations

import base64
import copy
import math
import os
import queue
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch

from anomsynth.analysis.analyze import AnalyzerConfig
from anomsynth.diffusion.edit import EditConfig
from anomsynth.diffusion.models import DDPMPytorchSettings, Denoiser, load_model
from anomsynth.diffusion.sampler import StepRecord
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import from_model_range, load_image, resize
from anomsynth.pipeline import Detection, Detector, DetectorConfig, default_analysis
from anomsynth.viz import heatmap, overlay, resize_nearest, segment_boundaries, side_by_side, to_uint8

MAX_SIDE = 512  # larger inputs are downscaled (keeping the aspect) before the edit and the analysis
SOURCES = {"built-in default": "default", "diffusers folder": "folder",
           "denoising-diffusion-pytorch checkpoint": "ddpm-pytorch"}


def auto_device() -> str:
    return "cuda" if torch.cuda.is_available() else "cpu"


# --- models ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ModelChoice:
    """Which denoiser a request uses. ``source``: default | folder | ddpm-pytorch; ``ddpm`` holds
    the denoising-diffusion-pytorch settings a checkpoint does not record."""

    source: str = "default"
    path: str = ""
    ddpm: DDPMPytorchSettings | None = None

    def key(self, builtin: str) -> tuple:
        if self.source == "default":
            return ("default", builtin)
        d = self.ddpm
        settings = None if d is None else (d.dim, tuple(d.dim_mults), d.objective, d.beta_schedule, d.timesteps,
                                           tuple(d.image_size))
        return (self.source, str(Path(self.path).expanduser().resolve()), settings)


def parse_ddpm_settings(dim, dim_mults: str, objective: str, schedule: str, timesteps, image_size: str
                        ) -> DDPMPytorchSettings:
    """UI values -> :class:`DDPMPytorchSettings` (one-line AnomsynthError on bad values)."""
    from anomsynth.cli.common import parse_size

    try:
        mults = tuple(int(v) for v in str(dim_mults).replace(" ", "").split(",") if v)
    except ValueError:
        raise AnomsynthError(f"dim_mults must be comma-separated integers, got {dim_mults!r}") from None
    if not mults:
        raise AnomsynthError("dim_mults must not be empty")
    return DDPMPytorchSettings(dim=int(dim), dim_mults=mults, objective=str(objective), beta_schedule=str(schedule),
                               timesteps=int(timesteps), image_size=parse_size(str(image_size)))


class ModelPool:
    """Loads each model once (at most ``max_models`` kept) and leases exclusive replicas.

    ``builtin`` is what "built-in default" means ("default" = assets/default-model; tests pass a
    tiny model's folder). ``allow_paths=False`` refuses user-given model paths (public Spaces).
    """

    def __init__(self, builtin: str | Path = "default", device: str = "cpu", max_models: int = 2,
                 allow_paths: bool = True):
        self.builtin, self.device, self.max_models, self.allow_paths = str(builtin), device, max_models, allow_paths
        self._lock = threading.Lock()  # guards _models
        self._load_lock = threading.Lock()  # models load one at a time
        self._models: dict[tuple, dict] = {}  # key -> {"template": Denoiser, "free": [replicas]}; insertion = LRU order
        self.loads = 0  # how many times a model was read from disk (tests check the cache)

    def _load(self, choice: ModelChoice) -> Denoiser:
        if choice.source == "default":
            return load_model(self.builtin, self.device)
        if not self.allow_paths:
            raise AnomsynthError("this app only serves its built-in model (model paths are disabled)")
        path = Path(choice.path.strip()).expanduser() if choice.path and choice.path.strip() else None
        if path is None:
            raise AnomsynthError("enter the model's path (a folder, or a .pt checkpoint)")
        if choice.source == "folder":
            if not path.is_dir():
                raise AnomsynthError(f"no such model folder: {path}")
            return load_model(path, self.device)
        if choice.source == "ddpm-pytorch":
            if path.suffix not in (".pt", ".pth", ".ckpt"):
                raise AnomsynthError(f"a denoising-diffusion-pytorch checkpoint ends in .pt, .pth or .ckpt: {path}")
            return load_model(path, self.device, choice.ddpm or DDPMPytorchSettings())
        raise AnomsynthError(f"unknown model source {choice.source!r}")

    def _entry(self, choice: ModelChoice) -> tuple[tuple, dict]:
        key = choice.key(self.builtin)
        with self._lock:
            entry = self._models.pop(key, None)
            if entry is not None:
                self._models[key] = entry  # most recently used last
                return key, entry
        with self._load_lock:
            with self._lock:
                entry = self._models.get(key)
            if entry is None:
                template = self._load(choice)
                with self._lock:
                    entry = self._models[key] = {"template": template, "free": []}
                    self.loads += 1
                    while len(self._models) > self.max_models:
                        self._models.pop(next(iter(self._models)))
        return key, entry

    def preload(self, choice: ModelChoice | None = None) -> Denoiser:
        """Load a model now (the app does this for the built-in one at start); returns the template."""
        return self._entry(choice or ModelChoice())[1]["template"]

    @contextmanager
    def lease(self, choice: ModelChoice) -> Iterator[Denoiser]:
        """An exclusive denoiser for ``choice`` (a free replica or a new copy); returned afterwards."""
        key, entry = self._entry(choice)
        with self._lock:
            denoiser = entry["free"].pop() if entry["free"] else None
        if denoiser is None:
            denoiser = copy.deepcopy(entry["template"])  # the template itself is never lent
        try:
            yield denoiser
        finally:
            with self._lock:
                if self._models.get(key) is entry:
                    entry["free"].append(denoiser)


# --- settings and input ------------------------------------------------------------------------


_EDIT_DEFAULTS = EditConfig()
_ANALYSIS_DEFAULTS = default_analysis()


@dataclass
class RunSettings:
    """The app's controls, as plain values (what the Gradio event passes); the defaults are the
    library's (EditConfig and the Detector's default analysis), so the app and the CLI agree."""

    strength_log10: float = math.log10(_EDIT_DEFAULTS.strength)
    steps: int = _EDIT_DEFAULTS.steps
    guidance: str = _EDIT_DEFAULTS.guidance
    sampler: str = _EDIT_DEFAULTS.sampler
    t_start: int = _EDIT_DEFAULTS.t_start or 0  # 0: from pure noise at T
    seed: int = _EDIT_DEFAULTS.seed
    eta: float = _EDIT_DEFAULTS.eta
    evaluate_at: str = _EDIT_DEFAULTS.evaluate_at
    features: str = _ANALYSIS_DEFAULTS.features
    upsample: str = _ANALYSIS_DEFAULTS.upsample
    segments: bool = _ANALYSIS_DEFAULTS.segments != "none"
    embedding: str = _ANALYSIS_DEFAULTS.embedding

    @property
    def strength(self) -> float:
        return float(10.0 ** float(self.strength_log10))


def _int(value, name: str, low: int | None = None) -> int:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise AnomsynthError(f"{name} must be a number, got {value!r}") from None
    if not np.isfinite(number) or number != int(number):
        raise AnomsynthError(f"{name} must be a whole number, got {value!r}")
    if low is not None and number < low:
        raise AnomsynthError(f"{name} must be at least {low}, got {int(number)}")
    return int(number)


def detector_config(settings: RunSettings, model: str = "default", device: str = "cpu") -> DetectorConfig:
    """The library config of one request; values are checked here or by the library."""
    try:
        strength_log10 = float(settings.strength_log10)
    except (TypeError, ValueError):
        raise AnomsynthError(f"guidance strength must be a number, got {settings.strength_log10!r}") from None
    if not np.isfinite(strength_log10) or not -3.0 <= strength_log10 <= 9.0:
        raise AnomsynthError(f"log10 guidance strength must be between -3 and 9, got {settings.strength_log10!r}")
    t_start = _int(settings.t_start, "t_start", 0)
    edit = EditConfig(guidance=str(settings.guidance), strength=settings.strength, sampler=str(settings.sampler),
                      steps=_int(settings.steps, "steps", 1), t_start=t_start or None, eta=float(settings.eta),
                      evaluate_at=str(settings.evaluate_at), seed=_int(settings.seed, "seed", 0))
    analysis = AnalyzerConfig(features=str(settings.features), upsample=str(settings.upsample),
                              segments="superpixel" if settings.segments else "none",
                              embedding=str(settings.embedding), device=device)
    return DetectorConfig(model=model, edit=edit, analysis=analysis, device=device)


def _decode_data_url(url: str) -> bytes:
    try:
        return base64.b64decode(url.split(",", 1)[1])
    except (IndexError, ValueError):
        raise AnomsynthError("the uploaded image data could not be decoded") from None


def prepare_input(value: Any, max_side: int = MAX_SIDE) -> tuple[torch.Tensor, list[str]]:
    """An upload (Gradio file payload dict, path, bytes, PIL image or array) -> ``(3, H, W)`` in
    [0, 1] and notes for the user. Images whose long side exceeds ``max_side`` are downscaled."""
    if value is None or (isinstance(value, dict) and not (value.get("path") or value.get("url"))):
        raise AnomsynthError("upload an image first (or pick an example)")
    if isinstance(value, dict):
        path, url = value.get("path"), value.get("url") or ""
        source = path if path else (_decode_data_url(url) if url.startswith("data:") else None)
        if source is None:
            raise AnomsynthError("the upload did not arrive; try again")
        name = value.get("orig_name") or (Path(path).name if path else "image")
    else:
        source, name = value, (Path(value).name if isinstance(value, (str, Path)) else "image")
    try:
        image = load_image(source)
    except AnomsynthError as error:
        message = str(error)
        if isinstance(source, (str, Path)):
            message = message.replace(str(source), name)
        raise AnomsynthError(message) from None
    notes = []
    h, w = image.shape[-2:]
    if max(h, w) > max_side:
        scale = max_side / max(h, w)
        size = (max(1, round(h * scale)), max(1, round(w * scale)))
        image = resize(image, size)
        notes.append(f"{name} is {w}x{h}; downscaled to {size[1]}x{size[0]} for the edit and the analysis")
    return image, notes


# --- one run, streamed ----------------------------------------------------------------------------


@dataclass
class Live:
    """A snapshot during sampling: step k of n, noise level t, pictures ``(h, w, 3)`` uint8."""

    step: int
    total: int
    t: int
    x_t: np.ndarray
    mu0: np.ndarray
    grad_norm: float
    elapsed: float


@dataclass
class Outcome:
    detection: Detection
    elapsed: float
    steps_done: int
    recording: Path | None = None


def _picture(batch: torch.Tensor, scale: int) -> np.ndarray:
    image = to_uint8(from_model_range(batch[0].detach().float().cpu()))
    return resize_nearest(image, (image.shape[0] * scale, image.shape[1] * scale)) if scale > 1 else image


def stream_detection(detector: Detector, image: torch.Tensor, seed: int, stop: threading.Event | None = None,
                     recorder=None, every_s: float = 0.25, live_scale: int = 4,
                     timeout_s: float | None = None) -> Iterator[Live | Outcome]:
    """Run ``detector.detect(image, seed)`` in a worker thread; yield :class:`Live` snapshots (the
    first step at once, then at most one per ``every_s`` seconds, and the last step), then one
    :class:`Outcome`. ``stop.set()`` ends sampling after the current step (the result is then the
    last mu0). ``recorder.log_step`` sees every step. Errors of the run are raised here.

    Closing the generator (the client went away) stops the worker too.
    """
    stop = stop or threading.Event()
    events: queue.Queue = queue.Queue()
    started = time.perf_counter()
    last = {"time": -1.0, "steps": 0}

    def on_step(record: StepRecord) -> bool:
        if recorder is not None:
            recorder.log_step(record)
        last["steps"] = record.step + 1
        now = time.perf_counter()
        final = record.step + 1 == record.total_steps
        if record.step == 0 or final or now - last["time"] >= every_s:
            last["time"] = now
            events.put(Live(record.step + 1, record.total_steps, record.t, _picture(record.x_t, live_scale),
                            _picture(record.x0_hat, live_scale), float(record.grad_norm.float().mean()),
                            now - started))
        return stop.is_set()

    def work():
        try:
            detection = detector.detect(image, seed=seed, callback=on_step)
            events.put(Outcome(detection, time.perf_counter() - started, last["steps"]))
        except BaseException as error:  # forwarded to the caller's thread
            events.put(error)

    worker = threading.Thread(target=work, name="anomsynth-detect", daemon=True)
    worker.start()
    try:
        while True:
            try:
                item = events.get(timeout=timeout_s)
            except queue.Empty:
                stop.set()
                raise AnomsynthError(f"the run took longer than {timeout_s:g} s and was stopped") from None
            if isinstance(item, BaseException):
                raise item
            yield item
            if isinstance(item, Outcome):
                return
    finally:
        stop.set()  # no-op after a finished run; ends a run whose caller left
        worker.join(timeout=0.1)


# --- pictures of a result ------------------------------------------------------------------------


def result_panels(detection: Detection) -> dict[str, np.ndarray]:
    """``(H, W, 3)`` uint8 pictures: input, edited, tsne (input | edited feature view), anomaly
    (heatmap), overlay, rgb_difference (heatmap), segments (boundaries on the input)."""
    a = detection.analysis
    image = to_uint8(detection.input)
    h, w = image.shape[:2]
    heat = heatmap(a.anomaly, cmap="inferno")
    panels = {
        "input": image,
        "edited": to_uint8(a.edited_aligned),
        "anomaly": heat,
        "overlay": overlay(image, heat, alpha=0.55),
        "rgb_difference": heatmap(a.rgb_difference, vmin=0.0, cmap="inferno"),
        "segments": segment_boundaries(image, a.segment_ids),
    }
    if a.embedding_input is not None and a.embedding_edited is not None:
        panels["tsne"] = side_by_side(resize_nearest(a.embedding_input, (h, w)),
                                      resize_nearest(a.embedding_edited, (h, w)), gap=6)
    return panels


def summary_markdown(outcome: Outcome, config: DetectorConfig, device: str, notes: list[str] = ()) -> str:
    d = outcome.detection
    t = d.timings
    e = config.edit
    parts = [f"**{'stopped' if d.stopped else 'done'}** in {outcome.elapsed:.1f} s on {device}: "
             f"{outcome.steps_done} {e.sampler.upper()} steps, guidance {e.guidance} (strength {e.strength:.3g}), "
             f"features {config.analysis.features}/{config.analysis.upsample}, seed {e.seed}.",
             f"edit {t.get('edit', 0):.1f} s, analysis {t.get('analysis', 0):.1f} s; anomaly score range "
             f"{float(np.min(d.anomaly)):.3f}–{float(np.max(d.anomaly)):.3f}."]
    parts += [f"*{n}*" for n in notes]
    return "  \n".join(parts)


def env_flag(name: str, default: bool) -> bool:
    value = os.environ.get(name)
    return default if value is None else value.strip().lower() not in ("0", "false", "no", "off", "")
