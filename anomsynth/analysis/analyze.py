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

import dataclasses
import time

import numpy as np
import torch

from anomsynth.analysis.analyzer_config import FUSED, AnalyzerConfig
from anomsynth.analysis.embed import joint_embedding, joint_features
from anomsynth.analysis.extractor import FeatureExtractor
from anomsynth.analysis.fusion import Calibration, calibrate, fuse
from anomsynth.analysis.registry import load_features
from anomsynth.analysis.results import SAMPLE_RULES, AnalysisResult, PreparedInput, combine_analyses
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

__all__ = [  # the Analyzer; the names of results, score, embed and segments it re-exports
    "Analyzer", "AnalysisResult", "PreparedInput", "SAMPLE_RULES", "combine_analyses",
    "orthonormal_span", "joint_features", "superpixel_count",
]


class Analyzer:
    """Set the input once, score many edits: ``prepared = analyzer.prepare(image (3, H, W), (h, w))``
    (segments, the compared input, the content null's expectation), then
    ``analyzer.analyze_edits(prepared, edits (N, 3, h, w)) -> AnalysisResult`` (combined by the
    config's ``sample_rule``); ``analyzer(image, edited)`` does both for one edit. Models load lazily.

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
        null (or with ``null="global"``)."""
        content = self._calibration.content if self._calibration is not None else None
        if content is None or self.config.null == "global" or self.config.features != FUSED:
            return {}, {}
        expected, spread = content.expected_and_spread(compared, spread=self.config.null == "content-spread")
        return ({s: expected[s] for s in self.spaces if s in expected},
                {s: spread[s] for s in self.spaces if s in spread})

    def to_input_size(self, scores: torch.Tensor, image: torch.Tensor) -> np.ndarray:
        """Score maps ``(S, h, w)`` at the pair's resolution -> ``(S, H, W)`` float32 at the
        input's, by the bilateral filter guided by the input (one kernel for all maps; bilinear
        when ``upsample="bilinear"``)."""
        size = tuple(image.shape[-2:])
        if tuple(scores.shape[-2:]) != size:
            method = "bilinear" if self.config.upsample == "bilinear" else "bilateral"
            scores = upsample(scores[None].float(), image[None].float(), method)[0]
        return scores.numpy().astype(np.float32)

    def prepare(self, image: torch.Tensor, edit_size: tuple[int, int] | None = None,
                segment_levels: np.ndarray | None = None) -> PreparedInput:
        """What depends on the input alone, computed once for all its edits: ``image (3, H, W)`` in
        [0, 1], its segments (``segment_levels`` ``(L, H, W)`` or ``(H, W)`` when already known),
        the input as the spaces compare it (at ``edit_size`` ``(h, w)``, the size of the edits to
        come, with ``compare_at="edit"``; None: the input's own) and the content null's
        expectation there."""
        _check_image("input", image)
        clock = time.perf_counter()
        image = image.float().clamp(0, 1)
        size = tuple(image.shape[-2:]) if edit_size is None else (int(edit_size[0]), int(edit_size[1]))
        guide = resize(image, size) if self.config.compare_at == "edit" else image
        levels = self.segment_levels(image) if segment_levels is None else np.asarray(segment_levels)
        levels = levels[None] if levels.ndim == 2 else levels
        segmented = time.perf_counter()
        expected, spread = self.expected(guide)
        timings = {"segments": segmented - clock, "content null": time.perf_counter() - segmented}
        return PreparedInput(image, levels, self.shown_level(levels), guide, expected, spread, timings)

    def __call__(self, image: torch.Tensor, edited: torch.Tensor, embedding: str | None = None) -> AnalysisResult:
        """One edit ``(3, h, w)`` of ``image (3, H, W)``: ``analyze_edits(prepare(image), [edited])``."""
        _check_image("edited", edited)
        return self.analyze_edits(self.prepare(image, tuple(edited.shape[-2:])), [edited], embedding)

    def analyze_edits(self, prepared: PreparedInput, edits, embedding: str | None = None) -> AnalysisResult:
        """Several edits ``(N, 3, h, w)`` (or a list of ``(3, h, w)``) of one prepared input ->
        one result: their analyses combined by the config's ``sample_rule``
        (:func:`~anomsynth.analysis.results.combine_analyses`), every edit's map in
        ``sample_maps``. ``embedding`` overrides the config's feature view, drawn for the first edit only."""
        edits = list(edits)
        if not edits:
            raise AnomsynthError("analyze_edits needs at least one edit")
        results = [self._analyze_one(prepared, e, embedding if k == 0 else "none") for k, e in enumerate(edits)]
        combined = combine_analyses(results, self.config.sample_rule)
        timings = dict(prepared.timings)
        for stage, seconds in combined.timings.items():
            timings[stage] = timings.get(stage, 0.0) + seconds
        return dataclasses.replace(combined, timings=timings, sample_maps=np.stack([r.anomaly for r in results]))

    def _analyze_one(self, prepared: PreparedInput, edited: torch.Tensor, embedding: str | None) -> AnalysisResult:
        """One edit ``(3, h, w)`` of the prepared input."""
        _check_image("edited", edited)
        c, times = self.config, {}
        clock = time.perf_counter()

        def lap(stage):
            nonlocal clock
            now = time.perf_counter()
            times[stage] = times.get(stage, 0.0) + now - clock
            clock = now

        image, guide = prepared.image, prepared.guide
        edited = edited.float().clamp(0, 1)
        if c.compare_at == "edit" and tuple(edited.shape[-2:]) != tuple(guide.shape[-2:]):
            raise AnomsynthError(f"the edit is {edited.shape[-2]}x{edited.shape[-1]}, the input was prepared for "
                                 f"{guide.shape[-2]}x{guide.shape[-1]} edits: prepare(image, edit_size=...)")
        pair = torch.stack([guide, edited if c.compare_at == "edit" else resize(edited, tuple(image.shape[-2:]))])
        edited_aligned = pair[1] if c.compare_at == "input" else resize(edited, tuple(image.shape[-2:]))
        lap("align")
        raw_maps, shown = {}, {}
        for space in self.spaces:  # spaces are scored at the pair's resolution, then the map is upsampled
            extractor = self.extractor_for(space)  # loading counts as its own stage
            lap("load")
            feats = extractor(pair)  # (2, C, h, w)
            lap(f"features {space}")
            with torch.inference_mode():
                raw_maps[space] = self.score(feats, guide.to(feats.device), extractor).float().cpu()
            lap(f"upsample+score {space}")
            shown[space] = feats
        expected, spread = prepared.expected, prepared.spread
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
        anomaly = segment_mean(raw, prepared.segment_levels).astype(np.float32)
        lap("segment_mean")
        rgb = rgb_difference(image[None], edited_aligned[None])[0].numpy().astype(np.float32)
        lap("rgb_difference")
        emb_a = emb_b = None
        method = c.embedding if embedding is None else embedding
        if method != "none":
            both = joint_features(shown, tuple(pair.shape[-2:]))
            emb_a, emb_b = joint_embedding(both[0], both[1], method=method)
        lap("embedding")
        return AnalysisResult(anomaly=anomaly, raw_score=raw.astype(np.float32), segment_ids=prepared.segment_ids,
                              rgb_difference=rgb, embedding_input=emb_a, embedding_edited=emb_b,
                              edited_aligned=edited_aligned, timings=times, space_scores=raw_maps,
                              segment_levels=prepared.segment_levels)


def _check_image(name: str, image: torch.Tensor) -> None:
    if image.ndim != 3 or image.shape[0] != 3:
        raise AnomsynthError(f"{name} image must be (3, H, W), got {tuple(image.shape)}")
