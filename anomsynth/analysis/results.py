"""What an analysis returns (:class:`AnalysisResult`) and how the analyses of one input's several
edits (samples) combine into one: :data:`SAMPLE_RULES`, :func:`combine_analyses` -- the one
function ``detect`` and the explore tools use."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch

from anomsynth.analysis.segments import segment_mean
from anomsynth.errors import AnomsynthError

if TYPE_CHECKING:
    from anomsynth.analysis.analyze import Analyzer


@dataclass
class AnalysisResult:
    """Everything at the input's size ``(H, W)`` unless said otherwise (numpy arrays)."""

    anomaly: np.ndarray  # (H, W) float32, after the segment mean
    raw_score: np.ndarray  # (H, W) float32, before segments (fused: the calibrated, fused map)
    segment_ids: np.ndarray  # (H, W) int64, -1 = not in any segment: the level at scale 1 (shown)
    rgb_difference: np.ndarray  # (H, W) float32 in [0, 1]
    embedding_input: np.ndarray | None  # (h, w, 3) float32 in [0, 1], feature-grid size (fused: of all its spaces)
    embedding_edited: np.ndarray | None  # (h, w, 3), same colour scale as embedding_input
    edited_aligned: torch.Tensor  # (3, H, W) the edit resized to the input
    timings: dict[str, float]  # seconds per stage
    space_scores: dict[str, np.ndarray] = field(default_factory=dict)  # (H, W) raw score per space (before calibration)
    segment_levels: np.ndarray | None = None  # (L, H, W) every segmentation the map is pooled over


def analyze_samples(analyzer: Analyzer, image: torch.Tensor, edits,
                    embedding: str | None = None) -> list[AnalysisResult]:
    """Each of several edits ``(3, h, w)`` of one ``image`` analysed: the input's segments computed
    once (by the first), the feature view (``embedding``; None: the config's) only for the first."""
    edits = list(edits)
    first = analyzer(image, edits[0], embedding=embedding)
    return [first] + [analyzer(image, e, segment_ids=first.segment_levels, embedding="none") for e in edits[1:]]


SAMPLE_RULES = {  # how the raw maps of one input's several edits combine, (N, H, W) -> (H, W)
    "mean": lambda stack: stack.mean(0),
    "median": lambda stack: np.median(stack, axis=0),
    "trimmed": lambda stack: np.sort(stack, axis=0)[1:-1].mean(0) if len(stack) > 2 else stack.mean(0),
    "min": lambda stack: stack.min(0),
    "lcb": lambda stack: stack.mean(0) - stack.std(0),
}


def combine_analyses(results: list[AnalysisResult], rule: str = "mean") -> AnalysisResult:
    """One input's analyses of several edits (the same segments) -> one: the raw scores and
    per-space scores combined by ``rule`` (:data:`SAMPLE_RULES`: ``mean``; ``median``, ``trimmed``
    = the mean without the lowest and highest, ``min`` = changed in every edit, ``lcb`` = the mean
    less the standard deviation over the edits: a change the edits agree on), the map the
    segment mean of the combined raw score (for ``mean`` the mean of the maps: the segment mean is
    linear); the RGB difference averaged; the feature view and aligned edit of the first;
    timings summed."""
    if rule not in SAMPLE_RULES:
        raise AnomsynthError(f"unknown sample rule {rule!r}; choose one of {', '.join(SAMPLE_RULES)}")
    if len(results) == 1:
        return results[0]
    first, reduce = results[0], SAMPLE_RULES[rule]

    def combine(arrays, how=reduce):
        return how(np.stack(arrays)).astype(np.float32)

    timings: dict[str, float] = {}
    for r in results:
        for stage, seconds in r.timings.items():
            timings[stage] = timings.get(stage, 0.0) + seconds
    raw = combine([r.raw_score for r in results])
    if rule == "mean":
        anomaly = combine([r.anomaly for r in results])
    else:
        levels = first.segment_levels
        anomaly = segment_mean(raw, levels).astype(np.float32) if levels is not None else raw
    return dataclasses.replace(
        first, anomaly=anomaly, raw_score=raw, timings=timings,
        rgb_difference=combine([r.rgb_difference for r in results], SAMPLE_RULES["mean"]),
        space_scores={space: combine([r.space_scores[space] for r in results]) for space in first.space_scores})
