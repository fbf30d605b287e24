"""Strength x start sweep: one edit per (strength, t_start) cell, same seed, same analysis.

Each cell's edit has the detector's samples (6 by default): its map combines theirs as ``detect``
does (the analyzer's ``sample_rule``, the mean by default), its RGB change is the mean of theirs;
the edit shown is sample 0's.

``t_start = None`` means "from pure noise at T" (the library's convention, as in
:class:`~anomsynth.diffusion.edit_config.EditConfig`); otherwise the input is noised to t_start
(paper units 1..T) and denoised from there. Each cell's sample 0 is
exactly an ``edit`` run with those settings and the seed; its map is scored against the input prepared
once (its segments and content null). Per cell: the anomaly map's and the RGB change's
mean over the image, and inside / outside a ground-truth mask when one is given, with the map's
average precision against the mask (scikit-learn's ``average_precision_score``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from anomsynth.diffusion.edit import edit_images, sample_batch
from anomsynth.diffusion.sampler import StepRecord
from anomsynth.errors import AnomsynthError
from anomsynth.pipeline import Detector


@dataclass
class SweepCell:
    strength: float
    t_start: int | None  # None = from pure noise at T
    edited: torch.Tensor  # (3, H, W) in [0, 1] at the input's size
    edited_model: torch.Tensor  # (3, h, w) at the model's
    anomaly: np.ndarray  # (H, W) float32
    rgb_change: np.ndarray  # (H, W) float32 in [0, 1]
    stats: dict = field(default_factory=dict)


@dataclass
class SweepResult:
    input: torch.Tensor
    strengths: list[float]
    t_starts: list[int | None]
    seed: int
    cells: list[SweepCell]  # row-major: strengths x t_starts
    mask: np.ndarray | None = None
    timings: dict[str, float] = field(default_factory=dict)

    def cell(self, strength: float, t_start: int | None) -> SweepCell:
        return self.cells[self.strengths.index(strength) * len(self.t_starts) + self.t_starts.index(t_start)]

    def summary(self) -> dict:
        """The numbers of every cell (t_start None: from pure noise at T)."""
        return {"seed": self.seed, "strengths": self.strengths, "t_starts": self.t_starts,
                "mask": self.mask is not None,
                "cells": [{"strength": c.strength, "t_start": c.t_start, **c.stats} for c in self.cells]}


def parse_numbers(text: str, kind=float, name: str = "values") -> list:
    try:
        values = [kind(float(v)) for v in text.split(",") if v.strip()]
    except ValueError:
        raise AnomsynthError(f"{name} must be comma-separated numbers, got {text!r}") from None
    if not values:
        raise AnomsynthError(f"give at least one of {name}")
    return values


def change_outside_inside(values: np.ndarray, mask: np.ndarray | None) -> dict[str, float]:
    """Mean of a map ``(H, W)`` over all pixels, and inside / outside a boolean ``mask`` (H, W)."""
    out = {"mean": float(values.mean())}
    if mask is not None:
        out["inside"] = float(values[mask].mean()) if mask.any() else float("nan")
        out["outside"] = float(values[~mask].mean()) if (~mask).any() else float("nan")
    return out


def cell_stats(anomaly: np.ndarray, rgb_change: np.ndarray, mask: np.ndarray | None) -> dict:
    """Summary numbers of one cell (see the module docstring)."""
    stats = {"anomaly": change_outside_inside(anomaly, mask), "rgb_change": change_outside_inside(rgb_change, mask)}
    if mask is not None:
        from sklearn.metrics import average_precision_score

        stats["ap"] = float(average_precision_score(mask.ravel(), anomaly.ravel())) if mask.any() else float("nan")
    return stats


def sweep(detector: Detector, image: torch.Tensor, strengths: Sequence[float], t_starts: Sequence[int | None],
          mask: np.ndarray | None = None, seed: int | None = None,
          callback: Callable[[StepRecord], bool | None] | None = None) -> SweepResult:
    """Edit ``image`` (3, H, W) in [0, 1] once per (strength, t_start) and analyse each edit.
    ``mask`` (H, W) bool marks the anomalous pixels, if known; a t_start of None: from pure noise."""
    timesteps = detector.denoiser.schedule.timesteps
    t_starts = [None if t is None else int(t) for t in t_starts]
    for t in t_starts:
        if t is not None and not 1 <= t <= timesteps:
            raise AnomsynthError(f"t-starts must be in 1..{timesteps} or none (from pure noise), got {t}")
    if mask is not None and mask.shape != tuple(image.shape[-2:]):
        raise AnomsynthError(f"mask is {mask.shape[1]}x{mask.shape[0]}, the image {image.shape[2]}x{image.shape[1]}")
    seed = detector.config.edit.seed if seed is None else int(seed)
    started = time.perf_counter()
    edits = []
    for strength in strengths:
        for t in t_starts:
            config = replace(detector.config.edit, strength=float(strength), t_start=t)
            batch, seeds = sample_batch([image], [seed], config.samples)
            edits.append(edit_images(detector.denoiser, batch, config, seeds, callback))
    edited_at = time.perf_counter()
    analyzer = detector.analyzer
    prepared = analyzer.prepare(image, tuple(edits[0].edited_model.shape[-2:]))
    analyses = [analyzer.analyze_edits(prepared, e.edited_model, embedding="none") for e in edits]  # as detect
    maps = [a.anomaly for a in analyses]
    rgb = [a.rgb_difference for a in analyses]  # the mean over the samples
    cells, k = [], 0
    for strength in strengths:
        for t in t_starts:
            cells.append(SweepCell(float(strength), t, edits[k].edited[0], edits[k].edited_model[0], maps[k], rgb[k],
                                   cell_stats(maps[k], rgb[k], mask)))
            k += 1
    timings = {"edit": edited_at - started, "analysis": time.perf_counter() - edited_at}
    return SweepResult(image, [float(s) for s in strengths], t_starts, seed, cells, mask, timings)
