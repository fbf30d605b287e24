"""Uncertainty over seeds: one image edited with N seeds in one batch, the maps' mean and spread.

The N edits run as one sampler batch (the image N times, seeds ``seed .. seed + N - 1``; noise
is drawn per sample from its own seed, so sample k equals a single run with seed ``seed + k``).
It is the detector's own samples path (``EditConfig.samples``, 6 by default) with every sample
kept; the input's segments are computed once. Its map (:attr:`SamplesResult.anomaly`) is the
detector's: the samples combined by the analyzer's ``sample_rule`` (the mean by default).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from anomsynth.diffusion.edit_config import MAX_SAMPLES
from anomsynth.diffusion.sampler import StepRecord
from anomsynth.errors import AnomsynthError
from anomsynth.pipeline import Detector


@dataclass
class SamplesResult:
    """N edits of one image. Maps (H, W) float32 at the input's size; images (3, H, W) in [0, 1]."""

    input: torch.Tensor
    seeds: list[int]
    edited: list[torch.Tensor]
    maps: list[np.ndarray]
    segment_ids: np.ndarray
    timings: dict[str, float] = field(default_factory=dict)
    stopped: bool = False
    rule: str = "mean"  # how the N maps combine into the anomaly map (AnalyzerConfig.sample_rule)
    combined: np.ndarray | None = None  # (H, W) float32 the detector's map; None: the mean of the maps

    @classmethod
    def from_detection(cls, detection, timings: dict[str, float] | None = None, rule: str = "mean") -> SamplesResult:
        """Every sample of a :class:`~anomsynth.pipeline.Detection` (its map combined by ``rule``)."""
        return cls(detection.input, list(detection.seeds), detection.sample_edited, list(detection.sample_maps),
                   detection.analysis.segment_ids, timings or {}, detection.stopped, rule, detection.anomaly)

    @property
    def mean(self) -> np.ndarray:
        """(H, W) float32: the mean of the N maps."""
        return np.mean(np.stack(self.maps), axis=0).astype(np.float32)

    @property
    def anomaly(self) -> np.ndarray:
        """(H, W) float32: the anomaly map of this instrument, the N maps combined by ``rule`` as
        ``detect`` combines them (the mean for the default rule)."""
        return self.mean if self.combined is None else self.combined

    def edited_stack(self) -> torch.Tensor:
        """(N, 3, H, W) the edits."""
        return torch.stack(self.edited)

    @property
    def std(self) -> np.ndarray:
        """(H, W) float32: per-pixel standard deviation of the N maps (population, ddof=0)."""
        return np.std(np.stack(self.maps), axis=0).astype(np.float32)


def detect_samples(detector: Detector, image: torch.Tensor, n: int, seed: int | None = None,
                   callback: Callable[[StepRecord], bool | None] | None = None) -> SamplesResult:
    """Edit ``image`` (3, H, W) in [0, 1] with seeds seed..seed+n-1 in one batch and analyse each
    edit: the detector's own samples path (``EditConfig.samples = n``), every sample kept."""
    if not 1 <= n <= MAX_SAMPLES:
        raise AnomsynthError(f"--samples must be between 1 and {MAX_SAMPLES}, got {n}")
    started = time.perf_counter()
    detection = detector.with_edit(samples=int(n)).detect(image, seed=seed, callback=callback)
    edit_seconds = detection.timings["edit"]
    timings = {"edit": edit_seconds, "analysis": time.perf_counter() - started - edit_seconds}
    return SamplesResult.from_detection(detection, timings, detector.analyzer.config.sample_rule)
