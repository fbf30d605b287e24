"""One detection run in a worker thread, streamed: live snapshots while sampling, every step kept.

:func:`stream_detection` runs :meth:`Detector.detect` in a worker thread and yields :class:`Live`
snapshots of x_t and mu0(x_t) (at most one per ``every_s`` seconds: encoding pictures for the page
costs the sampler time), an ``"analysis"`` marker when sampling ends, then one :class:`Outcome`.
Every step's x_t, mu0(x_t) and |g| are kept small (:class:`Frames`) for the step scrubber.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import torch

from anomsynth.diffusion.sampler import StepRecord
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import from_model_range
from anomsynth.pipeline import Detection, Detector
from anomsynth.viz import heatmap, resize_nearest, to_uint8

FRAME_SIDE = 128  # kept frames are at most this long a side (the model's resolution if smaller)


@dataclass
class Frames:
    """Every step of a run, small: ``x_t``/``mu0``/``grad`` lists of ``(h, w, 3)`` uint8 pictures
    (|g| on its own colour scale shared by all steps), with t and the mean |g| per step."""

    t: list[int] = field(default_factory=list)
    x_t: list[np.ndarray] = field(default_factory=list)
    mu0: list[np.ndarray] = field(default_factory=list)
    grad_maps: list[np.ndarray] = field(default_factory=list)  # (h, w) float32 per-pixel |g|
    grad_norm: list[float] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.t)

    def grad_picture(self, k: int) -> np.ndarray:
        """|g| of step k as a heatmap on one log10 scale for all steps (|g| spans decades over a run)."""
        top = max((float(g.max()) for g in self.grad_maps), default=1.0)
        top = top if top > 0 else 1.0
        low = top * 1e-3
        values = np.log10(np.maximum(self.grad_maps[k], low))
        return heatmap(values, vmin=np.log10(low), vmax=np.log10(top), cmap="magma")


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
    frames: Frames
    recording: object = None


def picture(batch: torch.Tensor, max_side: int = FRAME_SIDE) -> np.ndarray:
    """First image of a ``(B, 3, h, w)`` batch in [-1, 1] -> ``(h', w', 3)`` uint8, long side <= max_side."""
    image = to_uint8(from_model_range(batch[0].detach().float().cpu()))
    h, w = image.shape[:2]
    if max(h, w) > max_side:
        scale = max_side / max(h, w)
        image = resize_nearest(image, (max(1, round(h * scale)), max(1, round(w * scale))))
    return image


def grad_map(grad: torch.Tensor, max_side: int = FRAME_SIDE) -> np.ndarray:
    """``(B, C, h, w)`` gradient -> ``(h', w')`` float32 per-pixel norm of the first sample."""
    values = grad[0].detach().float().norm(dim=0).cpu().numpy().astype(np.float32)
    h, w = values.shape
    step = max(1, int(np.ceil(max(h, w) / max_side)))
    return values[::step, ::step]


def stream_detection(detector: Detector, image: torch.Tensor, seed: int, stop: threading.Event | None = None,
                     recorder=None, every_s: float = 1.0, timeout_s: float | None = None
                     ) -> Iterator[Live | str | Outcome]:
    """Run ``detector.detect(image, seed)`` in a worker thread; yield :class:`Live` snapshots (the
    first step at once, then at most one per ``every_s`` seconds, and the last step), the string
    ``"analysis"`` when sampling is over, then one :class:`Outcome`. ``stop.set()`` ends sampling
    after the current step (the result is then the last mu0). ``recorder.log_step`` sees every
    step. Errors of the run are raised here. Closing the generator stops the worker too.
    """
    stop = stop or threading.Event()
    events: queue.Queue = queue.Queue()
    started = time.perf_counter()
    abandoned = threading.Event()  # the caller left: end this run, leave the user's ``stop`` alone
    frames = Frames()
    last = {"time": -1.0}

    def on_step(record: StepRecord) -> bool:
        if recorder is not None:
            recorder.log_step(record)
        x_t, mu0 = picture(record.x_t), picture(record.x0_hat)
        norm = float(record.grad_norm.float().mean())
        frames.t.append(record.t)
        frames.x_t.append(x_t)
        frames.mu0.append(mu0)
        frames.grad_maps.append(grad_map(record.grad))
        frames.grad_norm.append(norm)
        now = time.perf_counter()
        final = record.step + 1 == record.total_steps
        if record.step == 0 or final or now - last["time"] >= every_s:
            last["time"] = now
            events.put(Live(record.step + 1, record.total_steps, record.t, x_t, mu0, norm, now - started))
        halt = stop.is_set() or abandoned.is_set()
        if final or halt:
            events.put("analysis")
        return halt

    def work():
        try:
            detection = detector.detect(image, seed=seed, callback=on_step)
            events.put(Outcome(detection, time.perf_counter() - started, len(frames), frames))
        except BaseException as error:  # forwarded to the caller's thread
            events.put(error)

    worker = threading.Thread(target=work, name="anomsynth-detect", daemon=True)
    worker.start()
    try:
        while True:
            try:
                item = events.get(timeout=timeout_s)
            except queue.Empty:
                abandoned.set()
                raise AnomsynthError(f"the run took longer than {timeout_s:g} s and was stopped") from None
            if isinstance(item, BaseException):
                raise item
            yield item
            if isinstance(item, Outcome):
                return
    finally:
        abandoned.set()  # no-op after a finished run; ends a run whose caller left
        worker.join(timeout=0.1)
