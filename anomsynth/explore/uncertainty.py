"""Uncertainty over seeds: one image edited with N seeds in one batch, the maps' mean and spread.

The N edits run as one sampler batch (the image N times, seeds ``seed .. seed + N - 1``; noise
is drawn per sample from its own seed, so sample k equals a single run with seed ``seed + k``).
The maps are scored against the input with everything that depends only on the input (its
features, segments, upsampling kernels) computed once.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from anomsynth.diffusion.edit import edit_images
from anomsynth.diffusion.sampler import StepRecord
from anomsynth.errors import AnomsynthError
from anomsynth.explore.shared import InputAnalysis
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

    @property
    def mean(self) -> np.ndarray:
        """(H, W) float32: the mean of the N maps (the anomaly map of this instrument)."""
        return np.mean(np.stack(self.maps), axis=0).astype(np.float32)

    def edited_stack(self) -> torch.Tensor:
        """(N, 3, H, W) the edits."""
        return torch.stack(self.edited)

    @property
    def std(self) -> np.ndarray:
        """(H, W) float32: per-pixel standard deviation of the N maps (population, ddof=0)."""
        return np.std(np.stack(self.maps), axis=0).astype(np.float32)


def detect_samples(detector: Detector, image: torch.Tensor, n: int, seed: int | None = None,
                   callback: Callable[[StepRecord], bool | None] | None = None) -> SamplesResult:
    """Edit ``image`` (3, H, W) in [0, 1] with seeds seed..seed+n-1 in one batch and analyse each edit."""
    if n < 1:
        raise AnomsynthError(f"--samples must be at least 1, got {n}")
    seed = detector.config.edit.seed if seed is None else int(seed)
    seeds = [seed + k for k in range(n)]
    started = time.perf_counter()
    result = edit_images(detector.denoiser, [image] * n, detector.config.edit, seeds, callback)
    edited_at = time.perf_counter()
    shared = InputAnalysis(detector.analyzer, image)
    maps = shared.maps(list(result.edited_model))
    timings = {"edit": edited_at - started, "analysis": time.perf_counter() - edited_at}
    return SamplesResult(image, seeds, result.edited, maps, shared.segment_ids, timings, result.stopped)
