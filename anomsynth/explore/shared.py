"""Analyse many edits of ONE input: what depends only on the input is computed once.

The instruments (uncertainty over seeds, mode comparison, anytime maps, sweeps) score several
edits against the same input. :class:`InputAnalysis` computes the input's features, its
segments and the JBU kernels (which depend only on the input, the guide) once, and then scores
a batch of edits. :meth:`InputAnalysis.maps` gives the *same* anomaly map as
``Analyzer(input, edit).anomaly`` (to float tolerance: the same features, upsampling, cosine
and segment mean); :meth:`InputAnalysis.preview_maps` a cheap approximation (cosine on the
feature grid, then the one-channel distance map upsampled with the same JBU kernels) for the
anytime maps at intermediate steps.
"""

from __future__ import annotations

import numpy as np
import torch

from anomsynth.analysis.analyze import Analyzer
from anomsynth.analysis.score import cosine_distance_map, cosine_from_sums
from anomsynth.analysis.segments import segment_mean
from anomsynth.analysis.upsample import JBUStack, bilinear
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import resize

FEATURE_BATCH = 8  # edits per feature-extractor call


class InputAnalysis:
    """``InputAnalysis(analyzer, image (3, H, W) in [0, 1])``; ``segment_ids`` may be passed when
    already computed for this image (``AnalysisResult.segment_ids``)."""

    def __init__(self, analyzer: Analyzer, image: torch.Tensor, segment_ids: np.ndarray | None = None):
        if image.ndim != 3 or image.shape[0] != 3:
            raise AnomsynthError(f"input image must be (3, H, W), got {tuple(image.shape)}")
        self.analyzer = analyzer
        self.image = image.float().clamp(0, 1)
        self.size = tuple(self.image.shape[-2:])
        self.segment_ids = analyzer.segments(self.image) if segment_ids is None else np.asarray(segment_ids)
        self.extractor = analyzer.extractor
        self.input_features = self.extractor(self.image[None])  # (1, C, h, w)
        config = analyzer.config
        # the shared path covers the default cosine + bilinear / parameter-free JBU, unranked;
        # anything else scores each (input, edit) pair with the analyzer itself
        self.shared = (self.extractor.distance == "cosine" and config.upsample_rank is None
                       and not (config.upsample == "jbu" and analyzer.jbu is not None))
        self._stages = None
        grid = tuple(self.input_features.shape[-2:])
        if self.shared and config.upsample == "jbu" and grid != self.size:
            self._jbu = JBUStack().to(self.input_features.device)
            self._stages = self._jbu.stages(grid, self.image[None].to(self.input_features))

    # -- pieces ---------------------------------------------------------------------------------

    def aligned(self, edits: list[torch.Tensor]) -> torch.Tensor:
        """Edits (3, h, w) in [0, 1], any size -> (N, 3, H, W) at the input's size, as the analyzer aligns them."""
        return torch.stack([resize(e.float().clamp(0, 1), self.size) for e in edits])

    def features(self, aligned: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) -> (N, C, h, w), in batches of FEATURE_BATCH."""
        return torch.cat([self.extractor(aligned[k:k + FEATURE_BATCH]) for k in range(0, len(aligned), FEATURE_BATCH)])

    def _upsample(self, feats: torch.Tensor) -> torch.Tensor:
        if self._stages is not None:
            return self._jbu(feats, self.image[None].to(feats), self._stages)
        return bilinear(feats, self.size)

    def raw_scores(self, edit_features: torch.Tensor) -> torch.Tensor:
        """Exact raw scores (N, H, W): channels upsampled in chunks, cosine from the sums."""
        n = edit_features.shape[0]
        chunk = max(1, self.analyzer.config.channel_chunk // max(1, n // 2))
        dot = torch.zeros((n, *self.size), device=edit_features.device)
        na, nb = torch.zeros_like(dot[:1]), torch.zeros_like(dot)
        with torch.inference_mode():
            for start in range(0, edit_features.shape[1], chunk):
                up_in = self._upsample(self.input_features[:, start:start + chunk])  # (1, c, H, W)
                up_ed = self._upsample(edit_features[:, start:start + chunk])  # (N, c, H, W)
                dot += (up_in * up_ed).sum(1)
                na += up_in.square().sum(1)
                nb += up_ed.square().sum(1)
            return cosine_from_sums(dot, na.expand_as(dot), nb).float().cpu()

    # -- maps -----------------------------------------------------------------------------------

    def maps(self, edits: list[torch.Tensor]) -> list[np.ndarray]:
        """Anomaly maps (H, W) float32 of each edit, equal to ``Analyzer(input, edit).anomaly``."""
        if not edits:
            return []
        aligned = self.aligned(edits)
        if not self.shared:
            return [self.analyzer(self.image, e).anomaly for e in aligned]
        raw = self.raw_scores(self.features(aligned)).numpy()
        return [segment_mean(r, self.segment_ids).astype(np.float32) for r in raw]

    def preview_maps(self, edits: list[torch.Tensor]) -> list[np.ndarray]:
        """Cheap maps (H, W) float32: 1 - cosine on the feature grid, upsampled as one channel
        with the same kernels, segment mean. An approximation of :meth:`maps` (the cosine of
        upsampled features is not the upsampled cosine)."""
        if not edits:
            return []
        aligned = self.aligned(edits)
        if self.extractor.distance != "cosine":
            return self.maps(edits)
        feats = self.features(aligned)
        with torch.inference_mode():
            grid = cosine_distance_map(self.input_features.expand_as(feats), feats)  # (N, h, w)
            raw = self._upsample_scalar(grid[:, None])[:, 0].float().cpu().numpy()
        return [segment_mean(r, self.segment_ids).astype(np.float32) for r in raw]

    def _upsample_scalar(self, grid: torch.Tensor) -> torch.Tensor:
        if tuple(grid.shape[-2:]) == self.size:
            return grid
        if self.analyzer.config.upsample == "jbu":
            if self._stages is None:
                self._jbu = JBUStack().to(grid.device)
                self._stages = self._jbu.stages(tuple(grid.shape[-2:]), self.image[None].to(grid))
            return self._jbu(grid, self.image[None].to(grid), self._stages)
        return bilinear(grid, self.size)


def change_outside_inside(values: np.ndarray, mask: np.ndarray | None) -> dict[str, float]:
    """Mean of a map ``(H, W)`` over all pixels, and inside / outside a boolean ``mask`` (H, W)."""
    out = {"mean": float(values.mean())}
    if mask is not None:
        out["inside"] = float(values[mask].mean()) if mask.any() else float("nan")
        out["outside"] = float(values[~mask].mean()) if (~mask).any() else float("nan")
    return out
