"""Where did the edit change the image? input + edited -> per-pixel anomaly map.

Stages (each timed): align (both images at the edit's resolution, ``compare_at="edit"``, or the
edit resized to the input's, ``"input"``) -> features of both images in each feature space ->
upsample to the input's size, guided by the input -> score (1 - cosine; Euclidean for ``lab`` and
``texture``; 1 - SSIM for ``ssim``) -> with several spaces (``features="fused"``), each space's
map calibrated against its null (the content null's expected score where the calibration has one,
:mod:`anomsynth.analysis.content_null`) and fused (:mod:`anomsynth.analysis.fusion`) -> segments of the
input (SAM / superpixels at several scales / none), made disjoint -> segment mean (superpixels:
the mean over the scales of each scale's segment mean) -> anomaly map. Also returned:
the RGB difference and a joint t-SNE/PCA picture of both images' features.

Memory: for channel-separable upsamplers (bilinear, parameter-free JBU) the cosine distance is
accumulated over chunks of channels, so full-resolution features are never held for all channels.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from anomsynth.analysis.analyzer_config import COMPARE_AT, FUSED, NULLS, SEGMENTERS, AnalyzerConfig
from anomsynth.analysis.embed import joint_embedding, joint_features
from anomsynth.analysis.extractor import FeatureExtractor
from anomsynth.analysis.fusion import Calibration, calibrate, fuse
from anomsynth.analysis.registry import load_features
from anomsynth.analysis.results import SAMPLE_RULES, AnalysisResult, analyze_samples, combine_analyses
from anomsynth.analysis.score import cosine_from_sums, feature_distance, orthonormal_span, rgb_difference
from anomsynth.analysis.segments import (
    disjoint_masks,
    load_sam,
    partition_ids,
    sam_masks,
    segment_mean,
    superpixel_count,
    superpixel_labels,
)
from anomsynth.analysis.upsample import JBUStack, load_featup_jbu, upsample
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import resize

__all__ = [  # the Analyzer; the names of analyzer_config, results, score, embed and segments it re-exports
    "Analyzer", "AnalyzerConfig", "AnalysisResult", "SAMPLE_RULES", "analyze_samples", "combine_analyses",
    "COMPARE_AT", "FUSED", "NULLS", "SEGMENTERS", "orthonormal_span", "joint_features", "superpixel_count",
]


class Analyzer:
    """``Analyzer(config)(input (3, H, W), edited (3, h, w)) -> AnalysisResult``; models load lazily.

    ``extractors`` (name -> FeatureExtractor) supplies ready extractors, e.g. the detector's
    ``unet`` features on the model it already loaded; ``extractor`` is the one of a single space.
    """

    def __init__(self, config: AnalyzerConfig | None = None, extractor: FeatureExtractor | None = None,
                 sam=None, jbu: JBUStack | None = None, extractors: dict[str, FeatureExtractor] | None = None):
        self.config = config or AnalyzerConfig()
        c = self.config
        if c.upsample == "jbu" and not c.jbu_checkpoint and jbu is None:
            raise AnomsynthError("upsample 'jbu' is FeatUp's learned JBU: give its weights (--jbu-checkpoint FILE); "
                                 "the parameter-free filter is 'bilateral'")
        self._extractors = dict(extractors or {})
        if extractor is not None:
            self._extractors[extractor.name if c.features == FUSED else c.features] = extractor
        self._sam, self._jbu = sam, jbu
        self._calibration = Calibration.load(c.calibration) if c.calibration else None
        self._expected_for: tuple[bytes, tuple[dict, dict]] | None = None  # the last input's (see expected)

    @property
    def spaces(self) -> tuple[str, ...]:
        c = self.config
        return tuple(c.fusion) if c.features == FUSED else (c.features,)

    def extractor_for(self, space: str) -> FeatureExtractor:
        if space not in self._extractors:
            c = self.config
            weights = c.weights if c.features != FUSED else None
            self._extractors[space] = load_features(space, weights, c.device)
        return self._extractors[space]

    @property
    def extractor(self) -> FeatureExtractor:
        """The extractor of the first space."""
        return self.extractor_for(self.spaces[0])

    @property
    def jbu(self) -> JBUStack | None:
        if self._jbu is None and self.config.jbu_checkpoint:
            self._jbu = load_featup_jbu(self.config.jbu_checkpoint)
        return self._jbu

    @property
    def sam(self):
        if self._sam is None:
            c = self.config
            if not c.sam_checkpoint:
                raise AnomsynthError("--segments sam needs --sam-checkpoint FILE (or use --segments superpixel)")
            self._sam = load_sam(c.sam_checkpoint, c.sam_kind, c.device)
        return self._sam

    def segment_levels(self, image: torch.Tensor) -> np.ndarray:
        """Disjoint segment ids ``(L, H, W)`` of ``image (3, H, W)``: superpixels at each of the
        ``superpixel_scales`` (L of them), or one level of SAM masks (or of none)."""
        c = self.config
        h, w = image.shape[-2:]
        if c.segments == "none":
            return np.full((1, h, w), -1, dtype=np.int64)
        min_area = c.min_segment_area if c.min_segment_area is not None else max(4, h * w // 2500)
        if c.segments == "sam":
            return disjoint_masks(sam_masks(image, self.sam, c.sam_settings), min_area)[None]
        count = c.superpixels or superpixel_count(h, w)
        return np.stack([partition_ids(superpixel_labels(image, n_segments=max(2, round(count * scale)),
                                                         compactness=c.superpixel_compactness), min_area)
                         for scale in c.superpixel_scales])

    def shown_level(self, levels: np.ndarray) -> np.ndarray:
        """``(L, H, W)`` levels -> the ``(H, W)`` one shown: superpixels at the scale nearest 1."""
        scales = self.config.superpixel_scales
        scales = scales if len(levels) == len(scales) else (1.0,) * len(levels)
        return levels[int(np.argmin([abs(np.log(s)) for s in scales]))]

    def score(self, feats: torch.Tensor, guide: torch.Tensor,
              extractor: FeatureExtractor | None = None) -> torch.Tensor:
        """Features of both images ``(2, C, h, w)``, guide ``(3, H, W)`` -> raw score ``(H, W)``."""
        c, ex = self.config, extractor or self.extractor
        size = tuple(guide.shape[-2:])
        guide2 = guide[None].to(feats).expand(2, -1, -1, -1)
        if ex.distance == "ssim":
            up = upsample(feats, guide2, "bilinear")
            return feature_distance(up[:1], up[1:], ex.distance)[0]
        if self.jbu is not None and c.upsample == "jbu":  # learned: channels mix, no chunks
            up = upsample(feats, guide2, "jbu", upsampler=self.jbu.to(feats.device))
            return feature_distance(up[:1], up[1:], ex.distance)[0]
        if ex.distance == "cosine":
            feats = orthonormal_span(feats, c.upsample_rank)  # exact unless upsample_rank is set
        stages = None
        if c.upsample == "bilateral" and tuple(feats.shape[-2:]) != size:
            bilateral = JBUStack().to(feats.device)
            stages = bilateral.stages(tuple(feats.shape[-2:]), guide[None].to(feats))  # shared by all chunks
        sums = [torch.zeros(size, device=feats.device) for _ in range(3)]
        for start in range(0, feats.shape[1], c.channel_chunk):
            chunk = feats[:, start:start + c.channel_chunk]
            up = bilateral(chunk, guide[None], stages) if stages else upsample(chunk, guide2, "bilinear")
            if ex.distance == "euclidean":
                sums[0] += (up[0] - up[1]).square().sum(0)
            else:
                sums[0] += (up[0] * up[1]).sum(0)
                sums[1] += up[0].square().sum(0)
                sums[2] += up[1].square().sum(0)
        if ex.distance == "euclidean":
            return sums[0].sqrt()
        return cosine_from_sums(*sums)

    def expected(self, compared: torch.Tensor) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """The content null's expected raw score per space ``(h, w)`` for the input as compared
        ``(3, h, w)``, and (``null="content-spread"``) its relative spread; empty without a content
        null (or with ``null="global"``). The last input's result is kept, so the N samples of one
        input ask once."""
        content = self._calibration.content if self._calibration is not None else None
        if content is None or self.config.null == "global" or self.config.features != FUSED:
            return {}, {}
        key = compared.float().contiguous().numpy().tobytes()
        if self._expected_for is None or self._expected_for[0] != key:
            expected, spread = content.expected_and_spread(compared, spread=self.config.null == "content-spread")
            self._expected_for = (key, ({s: expected[s] for s in self.spaces if s in expected},
                                        {s: spread[s] for s in self.spaces if s in spread}))
        return self._expected_for[1]

    def to_input_size(self, scores: torch.Tensor, image: torch.Tensor) -> np.ndarray:
        """Score maps ``(S, h, w)`` at the pair's resolution -> ``(S, H, W)`` float32 at the
        input's, by the bilateral filter guided by the input (one kernel for all maps; bilinear
        when ``upsample="bilinear"``)."""
        size = tuple(image.shape[-2:])
        if tuple(scores.shape[-2:]) != size:
            method = "bilinear" if self.config.upsample == "bilinear" else "bilateral"
            scores = upsample(scores[None].float(), image[None].float(), method)[0]
        return scores.numpy().astype(np.float32)

    def compared_pair(self, image: torch.Tensor, edited: torch.Tensor) -> torch.Tensor:
        """The two images the spaces compare, ``(2, 3, h, w)``: at the edit's size or the input's."""
        if self.config.compare_at == "edit":
            return torch.stack([resize(image, tuple(edited.shape[-2:])), edited])
        return torch.stack([image, resize(edited, tuple(image.shape[-2:]))])

    def __call__(self, image: torch.Tensor, edited: torch.Tensor, segment_ids: np.ndarray | None = None,
                 embedding: str | None = None) -> AnalysisResult:
        """``segment_ids`` of this input, ``(L, H, W)`` levels (``AnalysisResult.segment_levels``) or
        one ``(H, W)`` segmentation, when already computed, are reused;
        ``embedding`` overrides the config's feature view (e.g. ``"none"`` for many edits)."""
        for name, t in (("input", image), ("edited", edited)):
            if t.ndim != 3 or t.shape[0] != 3:
                raise AnomsynthError(f"{name} image must be (3, H, W), got {tuple(t.shape)}")
        c, times = self.config, {}
        clock = time.perf_counter()

        def lap(stage):
            nonlocal clock
            now = time.perf_counter()
            times[stage] = times.get(stage, 0.0) + now - clock
            clock = now

        image = image.float().clamp(0, 1)
        edited = edited.float().clamp(0, 1)
        pair = self.compared_pair(image, edited)
        edited_aligned = pair[1] if c.compare_at == "input" else resize(edited, tuple(image.shape[-2:]))
        lap("align")
        raw_maps, shown = {}, {}
        guide = pair[0]  # spaces are scored at the pair's resolution, then the map is upsampled
        for space in self.spaces:
            extractor = self.extractor_for(space)  # loading counts as its own stage
            lap("load")
            feats = extractor(pair)  # (2, C, h, w)
            lap(f"features {space}")
            with torch.inference_mode():
                raw_maps[space] = self.score(feats, guide.to(feats.device), extractor).float().cpu()
            lap(f"upsample+score {space}")
            shown[space] = feats
        expected, spread = self.expected(guide)
        lap("content null")
        maps = list(raw_maps.values()) + [torch.from_numpy(v) for v in (*expected.values(), *spread.values())]
        upsampled = list(self.to_input_size(torch.stack(maps), image))
        raw_maps = dict(zip(raw_maps, upsampled[:len(raw_maps)]))
        expected = dict(zip(expected, upsampled[len(raw_maps):len(raw_maps) + len(expected)]))
        spread = dict(zip(spread, upsampled[len(raw_maps) + len(expected):]))
        lap("upsample maps")
        if c.features == FUSED:
            calibration = self._calibration
            calibrated = [calibrate(v, calibration.stats(k) if calibration else None, expected.get(k), spread.get(k))
                          for k, v in raw_maps.items()]
            raw = fuse(calibrated, c.fusion_rule)
            lap("calibrate+fuse")
        else:
            raw = raw_maps[c.features]
        levels = self.segment_levels(image) if segment_ids is None else np.asarray(segment_ids)
        levels = levels[None] if levels.ndim == 2 else levels
        lap("segments")
        anomaly = segment_mean(raw, levels).astype(np.float32)
        lap("segment_mean")
        rgb = rgb_difference(image[None], edited_aligned[None])[0].numpy().astype(np.float32)
        lap("rgb_difference")
        emb_a = emb_b = None
        method = c.embedding if embedding is None else embedding
        if method != "none":
            both = joint_features(shown, tuple(pair.shape[-2:]))
            emb_a, emb_b = joint_embedding(both[0], both[1], method=method)
        lap("embedding")
        return AnalysisResult(anomaly=anomaly, raw_score=raw.astype(np.float32), segment_ids=self.shown_level(levels),
                              rgb_difference=rgb, embedding_input=emb_a, embedding_edited=emb_b,
                              edited_aligned=edited_aligned, timings=times, space_scores=raw_maps,
                              segment_levels=levels)
