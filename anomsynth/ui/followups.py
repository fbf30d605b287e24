"""Events that compute more from the session's last run: Inpaint (what would the model put where
the map flags?) and the perfect edit (the analysis given a bundled example's clean twin)."""

from __future__ import annotations

import os
import threading
import time
from collections import OrderedDict
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from types import SimpleNamespace

import numpy as np
import torch

from anomsynth.analysis.score import hottest_segment_share
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import array_to_tensor, load_image
from anomsynth.pipeline import Detector
from anomsynth.ui.controls import ANALYSIS_FIELDS, detector_config
from anomsynth.ui.examples import image_key
from anomsynth.ui.feedback import guarded, warned
from anomsynth.ui.model_pool import ModelChoice, ModelPool
from anomsynth.ui.panels import Result, map_picture, shared_scale
from anomsynth.ui.run_events import model_spec
from anomsynth.ui.session import session
from anomsynth.viz import side_by_side, to_uint8


def inpaint_flagged(pool: ModelPool, state) -> dict:
    """The Inpaint button: the last run's model re-synthesises the pixels the threshold flags
    without being shown them (``anomsynth.diffusion.inpaint``): what would it put there?"""
    from anomsynth.diffusion.inpaint import InpaintConfig, inpaint_images

    s = session(state)
    if not s.results or s.model is None:
        return warned("inpaint_status", "run first: the flagged pixels come from the anomaly map and the threshold")
    main = s.results[0]
    mask = main.anomaly >= s.threshold
    if not mask.any():
        return warned("inpaint_status", f"no pixel is at or above the threshold {s.threshold:.3f}; lower it")
    config = InpaintConfig(seed=int(main.settings.get("seed", 0)))

    def fill() -> dict:
        with pool.lease(s.model) as denoiser:
            result = inpaint_images(denoiser, [array_to_tensor(main.input)], [torch.from_numpy(mask)], config)
        return {"inpainted": to_uint8(result.inpainted[0]),
                "inpaint_status": f"{100 * mask.mean():.1f}% of the pixels (score ≥ {s.threshold:.3f}) re-synthesised "
                                   f"in {result.seconds:.1f} s: {config.steps} DDIM steps from noise, each resampled "
                                   f"{config.resample}×, seed {config.seed}; the rest is the input. "
                                   f"`python -m anomsynth inpaint IMAGE --mask anomaly.npy "
                                   f"--threshold {s.threshold:.4g}` (the map from the zip) does the same."}

    return guarded("inpaint_status", "inpainting", fill)


class PerfectEdits:
    """The analysis of each bundled example given its clean twin, computed once per process and
    shared by every session: by (example, model, analysis settings); the edit's settings do not
    enter (the twin is the edit). One background worker computes them (the defaults' at start,
    others right after a run of an example), each job starting only while no visitor's run holds
    a model (:meth:`ModelPool.wait_until_idle`) -- the defaults' only once none has for
    ``quiet_s`` seconds -- so the button only draws: the content null's
    expectation at the twin's full resolution is the slow part (seconds to a minute on a busy CPU).
    What is asked for last is computed first. At most ``max_entries`` results are kept (each two
    ``(H, W)`` maps)."""

    def __init__(self, pool: ModelPool, device: str, examples, max_entries: int = 24, quiet_s: float = 30.0):
        self.pool, self.device, self.max_entries, self.quiet_s = pool, device, max_entries, quiet_s
        self.examples = {e.key: e for e in examples if e.twin_path is not None}
        self._futures: OrderedDict[tuple, Future] = OrderedDict()
        self._pending: OrderedDict[tuple, tuple] = OrderedDict()  # key -> the job's arguments; last = next
        self._warming: set[tuple] = set()  # pending keys only warm() asked for: they wait for a quiet server
        self._lock = threading.Condition()
        self._worker: threading.Thread | None = None

    def key(self, image_key: str, choice: ModelChoice, settings: dict) -> tuple:
        analysis = tuple((name, str(settings.get(name))) for name in ANALYSIS_FIELDS if name != "embedding")
        return image_key, choice.key(self.pool.builtin), analysis

    def get(self, image_key: str, choice: ModelChoice, settings: dict, segment_levels=None,
            warming: bool = False) -> Future | None:
        """The future ``(twin (3, H, W), maps)`` for an example (None: not an example);
        ``warming``: nobody asked yet (:meth:`warm`)."""
        example = self.examples.get(image_key)
        if example is None:
            return None
        key = self.key(image_key, choice, settings)
        with self._lock:
            future = self._futures.pop(key, None)
            if future is None or (future.done() and future.exception() is not None):  # a failure is retried
                future = Future()
                self._pending[key] = (future, example, choice, dict(settings), segment_levels)
                if warming:
                    self._warming.add(key)
            if not warming:
                self._warming.discard(key)
            if key in self._pending:
                self._pending.move_to_end(key)  # asked for again: next in line
            self._futures[key] = future  # most recently used last
            while len(self._futures) > self.max_entries:
                self._futures.popitem(last=False)  # a pending job still runs: someone may wait for it
            if self._worker is None:
                self._worker = threading.Thread(target=self._work, name="anomsynth-perfect-edits", daemon=True)
                self._worker.start()
            self._lock.notify()
        return future

    def warm(self, settings: dict, choice: ModelChoice | None = None) -> None:
        """Start computing every example's perfect edit with ``settings`` (in the background)."""
        for key in reversed(list(self.examples)):  # the first example first
            self.get(key, choice or ModelChoice(), settings, warming=True)

    def _work(self) -> None:
        try:  # below the runs: on a busy CPU a visitor's run goes first (Linux: a thread is a task)
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)
        except (AttributeError, OSError):
            pass
        while True:
            with self._lock:
                while not self._pending:
                    self._lock.wait()
                quiet_s = self.quiet_s if next(reversed(self._pending)) in self._warming else 0.0
            if not self.pool.wait_until_idle(timeout=1.0, quiet_s=quiet_s):
                continue  # a job starts between visitors' runs, not in their way; look again for a newer one
            with self._lock:
                if not self._pending:
                    continue
                key, (future, *job) = self._pending.popitem(last=True)
                self._warming.discard(key)
            if not future.set_running_or_notify_cancel():
                continue
            try:
                future.set_result(self._compute(*job))
            except BaseException as error:  # handed to whoever waits for it
                future.set_exception(error)

    def _compute(self, example, choice: ModelChoice, settings: dict, segment_levels):
        config = detector_config(settings, model=model_spec(self.pool, choice), device=self.device)
        if segment_levels is not None:
            segment_levels = np.asarray(segment_levels, dtype=np.int64)
        image, twin = load_image(example.image_path), load_image(example.twin_path)
        with self.pool.lease(choice, background=True) as denoiser:
            analyzer = Detector(config, denoiser=denoiser).analyzer
            prepared = analyzer.prepare(image, tuple(twin.shape[-2:]), segment_levels)
            ideal = analyzer.analyze_edits(prepared, [twin], embedding="none")
        return twin, SimpleNamespace(anomaly=ideal.anomaly, segment_ids=ideal.segment_ids)  # the two maps drawn


def perfect_edit(perfect: PerfectEdits, state, timeout_s: float = 600.0) -> dict:
    """The *Compare with a perfect edit* button (bundled examples): the last run's analysis with
    the example's clean twin (the scene without its anomalies) as the edit, beside the model's map
    on one colour scale: what the map would be if the model removed the anomaly and nothing else."""
    started = time.perf_counter()
    s = session(state)
    if not s.results or s.model is None:
        return warned("perfect_status", "run first: the perfect edit is compared with the last run's map")
    main = s.results[0]
    future = perfect.get(image_key(main.input), s.model, main.settings, main.segment_levels)
    if future is None:
        return warned("perfect_status", "only the bundled examples have a clean twin (the scene without its "
                                        "anomalies); click one and run")

    def compare() -> dict:
        try:
            twin, ideal = future.result(timeout=timeout_s)
        except FutureTimeout:
            raise AnomsynthError(f"the perfect edit took longer than {timeout_s:g} s; try again later") from None
        out = perfect_outputs(twin, ideal, main)
        out["perfect_status"] += f" (ready {time.perf_counter() - started:.2f} s after the click)"
        return out

    return guarded("perfect_status", "perfect edit", compare)


def perfect_outputs(twin: torch.Tensor, ideal, main: Result) -> dict:
    """The perfect-edit panel (twin | map given it | the model's map, one colour scale) and its text."""
    scale = shared_scale([ideal.anomaly, main.anomaly])
    picture = side_by_side(to_uint8(twin), map_picture(ideal.anomaly, scale), map_picture(main.anomaly, scale), gap=6)
    text = (f"Left to right: the clean twin, the map given it as the edit, the map given the model's edit "
            f"(one colour scale, {scale[0]:.3g} to {scale[1]:.3g}). ")
    truth = main.ground_truth
    if truth is not None and truth.any():
        from sklearn.metrics import average_precision_score

        (ap_ideal, share_ideal), (ap_model, share_model) = (
            (average_precision_score(truth.ravel(), m.ravel()), hottest_segment_share(m, ideal.segment_ids, truth))
            for m in (ideal.anomaly, main.anomaly))
        text += (f"AP **{ap_ideal:.2f}** given the twin, {ap_model:.2f} given the model's edit; the hottest "
                 f"segment is {100 * share_ideal:.0f}% on the anomaly given the twin, {100 * share_model:.0f}% "
                 "given the model's edit. Where the twin's map is hot and the model's is not, the edit kept the "
                 "anomaly.")
    return {"perfect": picture, "perfect_status": text}
