"""The app's models: which denoiser a request asked for, loaded once, lent out as replicas.

A :class:`ModelPool` loads each model once and hands every running request its own replica (a
deep copy), so no module is ever used by two requests at the same time (the ``unet`` feature
extractor registers forward hooks on the network; shared, two requests would read each other's
activations).
"""

from __future__ import annotations

import copy
import os
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from anomsynth.devices import AUTO, resolve_device
from anomsynth.diffusion.ddpm_checkpoints import DDPMPytorchSettings
from anomsynth.diffusion.denoiser import Denoiser
from anomsynth.diffusion.loaders import load_model
from anomsynth.errors import AnomsynthError

SOURCES = {"built-in default": "default", "diffusers folder": "folder",
           "denoising-diffusion-pytorch checkpoint": "ddpm-pytorch"}


def model_defaults() -> dict:
    """The page's model controls at their defaults, by input name: the built-in model, and for a
    denoising-diffusion-pytorch checkpoint the architecture of :class:`DDPMPytorchSettings`."""
    from anomsynth.ui.paper_mode import BUILTIN

    ddpm = DDPMPytorchSettings()
    return dict(source="built-in default", model_path="", ddpm_dim=ddpm.dim,
                ddpm_mults=",".join(map(str, ddpm.dim_mults)), ddpm_objective=ddpm.objective,
                ddpm_schedule=ddpm.beta_schedule, ddpm_timesteps=ddpm.timesteps,
                ddpm_size="x".join(map(str, ddpm.image_size)), configuration=BUILTIN)


def auto_device() -> str:
    """The device ``auto`` names here (:func:`anomsynth.devices.resolve_device`)."""
    return str(resolve_device(AUTO))


def env_flag(name: str, default: bool) -> bool:
    """An on/off environment variable: 0, false, no, off or empty mean off."""
    value = os.environ.get(name)
    return default if value is None else value.strip().lower() not in ("0", "false", "no", "off", "")


@dataclass(frozen=True)
class ModelChoice:
    """Which denoiser a request uses. ``source``: default | folder | ddpm-pytorch | paper (``path``:
    the paper's model spec, ``authors-rugd:PATH``, found by the server); ``ddpm`` holds
    the denoising-diffusion-pytorch settings a checkpoint does not record."""

    source: str = "default"
    path: str = ""
    ddpm: DDPMPytorchSettings | None = None

    def key(self, builtin: str) -> tuple:
        if self.source == "default":
            return ("default", builtin)
        if self.source == "paper":
            return ("paper", self.path)
        d = self.ddpm
        settings = None if d is None else (d.dim, tuple(d.dim_mults), d.objective, d.beta_schedule, d.timesteps,
                                           tuple(d.image_size))
        return (self.source, str(Path(self.path).expanduser().resolve()), settings)


def parse_ddpm_settings(dim, dim_mults: str, objective: str, schedule: str, timesteps, image_size: str
                        ) -> DDPMPytorchSettings:
    """UI values -> :class:`DDPMPytorchSettings` (one-line AnomsynthError on bad values)."""
    from anomsynth.imageio import parse_size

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
        self._foreground = 0  # leases out for a visitor's request (not background work)
        self._released = time.monotonic()  # when the last of them came back (start: the pool's creation)
        self._idle = threading.Condition()  # notified when one comes back
        self.returned = 0  # leases returned so far, visitors' and background ones (the idle trimmer reads it)
        self.loads = 0  # how many times a model was read from disk (tests check the cache)

    def _load(self, choice: ModelChoice) -> Denoiser:
        if choice.source == "default":
            return load_model(self.builtin, self.device)
        if choice.source == "paper":  # the operator's weights (anomsynth.ui.paper_mode), not a visitor's path
            return load_model(choice.path, self.device)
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
    def lease(self, choice: ModelChoice, background: bool = False) -> Iterator[Denoiser]:
        """An exclusive denoiser for ``choice`` (a free replica or a new copy); returned afterwards.
        ``background=True``: work nobody waits for, which :meth:`wait_until_idle` does not count."""
        key, entry = self._entry(choice)
        with self._lock:
            denoiser = entry["free"].pop() if entry["free"] else None
        if denoiser is None:
            denoiser = copy.deepcopy(entry["template"])  # the template itself is never lent
        if not background:
            with self._idle:
                self._foreground += 1
        try:
            yield denoiser
        finally:
            with self._lock:
                if self._models.get(key) is entry:
                    entry["free"].append(denoiser)
                self.returned += 1
            if not background:
                with self._idle:
                    self._foreground -= 1
                    self._released = time.monotonic()
                    self._idle.notify_all()

    def wait_until_idle(self, timeout: float | None = None, quiet_s: float = 0.0) -> bool:
        """Block while a visitor's lease is out, and until none has been for ``quiet_s`` seconds
        (background work starts between runs, not in their way); False if ``timeout`` seconds
        passed first."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._idle:
            while True:
                now = time.monotonic()
                left = None if self._foreground else quiet_s - (now - self._released)
                if left is not None and left <= 0:
                    return True
                if deadline is not None:
                    if now >= deadline:
                        return False
                    left = deadline - now if left is None else min(left, deadline - now)
                self._idle.wait(left)

