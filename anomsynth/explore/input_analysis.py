"""Analyse many edits of ONE input: what depends only on the input is computed once.

The instruments (uncertainty over seeds, mode comparison, anytime maps, sweeps) score several
edits against the same input. :class:`InputAnalysis` segments the input once and runs the
analyzer on each edit without the feature view, so :meth:`InputAnalysis.maps` gives the *same*
anomaly map as ``Analyzer(input, edit).anomaly``, and :meth:`InputAnalysis.sample_map` combines
one input's samples exactly as ``detect`` does: :func:`~anomsynth.analysis.results.combine_analyses`
with the analyzer's ``sample_rule``. Since the analysis scores at the edit's
resolution and upsamples one map, an exact map costs little; :meth:`preview_maps` is the same.
"""

from __future__ import annotations

import numpy as np
import torch

from anomsynth.analysis.analyze import Analyzer
from anomsynth.analysis.results import AnalysisResult, combine_analyses
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import resize


class InputAnalysis:
    """``InputAnalysis(analyzer, image (3, H, W) in [0, 1])``; ``segment_levels`` may be passed when
    already computed for this image (``AnalysisResult.segment_levels``); ``segment_ids`` is the
    ``(H, W)`` level shown."""

    def __init__(self, analyzer: Analyzer, image: torch.Tensor, segment_levels: np.ndarray | None = None):
        if image.ndim != 3 or image.shape[0] != 3:
            raise AnomsynthError(f"input image must be (3, H, W), got {tuple(image.shape)}")
        self.analyzer = analyzer
        self.image = image.float().clamp(0, 1)
        self.size = tuple(self.image.shape[-2:])
        levels = analyzer.segment_levels(self.image) if segment_levels is None else segment_levels
        self.segment_levels = np.asarray(levels)
        self.segment_ids = analyzer.shown_level(self.segment_levels)

    def aligned(self, edits: list[torch.Tensor]) -> torch.Tensor:
        """Edits (3, h, w) in [0, 1], any size -> (N, 3, H, W) at the input's size."""
        return torch.stack([resize(e.float().clamp(0, 1), self.size) for e in edits])

    def analyses(self, edits: list[torch.Tensor]) -> list[AnalysisResult]:
        """Each edit (3, h, w) analysed against the input (its segments computed once, no feature view)."""
        return [self.analyzer(self.image, e, segment_ids=self.segment_levels, embedding="none") for e in edits]

    def maps(self, edits: list[torch.Tensor]) -> list[np.ndarray]:
        """Anomaly maps (H, W) float32 of each edit, equal to ``Analyzer(input, edit).anomaly``."""
        return [a.anomaly for a in self.analyses(edits)]

    def sample_map(self, edits: list[torch.Tensor]) -> np.ndarray:
        """(H, W) float32: one input's map from several samples' edits, combined like ``detect``
        (:func:`~anomsynth.analysis.results.combine_analyses`, the analyzer's ``sample_rule``):
        equal to the detector's map when ``edits`` are its samples."""
        return combine_analyses(self.analyses(edits), self.analyzer.config.sample_rule).anomaly

    def preview_maps(self, edits: list[torch.Tensor]) -> list[np.ndarray]:
        """The maps of intermediate predictions (the same scoring as :meth:`maps`)."""
        return self.maps(edits)


def change_outside_inside(values: np.ndarray, mask: np.ndarray | None) -> dict[str, float]:
    """Mean of a map ``(H, W)`` over all pixels, and inside / outside a boolean ``mask`` (H, W)."""
    out = {"mean": float(values.mean())}
    if mask is not None:
        out["inside"] = float(values[mask].mean()) if mask.any() else float("nan")
        out["outside"] = float(values[~mask].mean()) if (~mask).any() else float("nan")
    return out
