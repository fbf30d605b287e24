"""What an analysis takes and returns: one input made ready for its edits (:class:`PreparedInput`),
the result (:class:`AnalysisResult`), and how the analyses of one input's several edits (samples)
combine into one (:data:`SAMPLE_RULES`, :func:`combine_analyses`, which
:meth:`Analyzer.analyze_edits <anomsynth.analysis.analyze.Analyzer.analyze_edits>` applies)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import torch

from anomsynth.analysis.segments import segment_mean
from anomsynth.errors import AnomsynthError


@dataclass
class PreparedInput:
    """One input made ready for any number of its edits (:meth:`Analyzer.prepare
    <anomsynth.analysis.analyze.Analyzer.prepare>`): what depends on the input alone."""

    image: torch.Tensor  # (3, H, W) float32 in [0, 1]
    segment_levels: np.ndarray  # (L, H, W) int64 disjoint segment ids per level (-1 = none)
    segment_ids: np.ndarray  # (H, W) the level shown
    guide: torch.Tensor  # (3, h, w) the input as the spaces compare it (at the edits' size or its own)
    expected: dict[str, np.ndarray]  # space -> (h, w) the content null's expected raw score ({}: no content null)
    spread: dict[str, np.ndarray]  # space -> (h, w) its relative spread (null="content-spread" only)
    timings: dict[str, float]  # seconds: "segments", "content null"

    @property
    def edit_size(self) -> tuple[int, int]:
        """``(h, w)``: the size of the image the spaces compare with the edits."""
        return tuple(self.guide.shape[-2:])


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
    sample_maps: np.ndarray | None = None  # (N, H, W) float32 each edit's own anomaly map (Analyzer.analyze_edits)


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
