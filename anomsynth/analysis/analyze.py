"""Where did the edit change the image? input + edited -> per-pixel anomaly map.

Stages (each timed): align (edited resized to the input's size) -> features of both images at the
network's input size -> upsample to the input's size, guided by the input -> score (1 - cosine,
or 1 - SSIM for ``ssim``) -> segments of the input (SAM / superpixels / none), made disjoint ->
segment mean -> anomaly map. Also returned: the RGB difference and a joint t-SNE/PCA picture of
both feature maps.

Memory: for channel-separable upsamplers (bilinear, parameter-free JBU) the cosine distance is
accumulated over chunks of channels, so full-resolution features are never held for all channels.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from anomsynth.analysis.embed import joint_embedding
from anomsynth.analysis.features import FeatureExtractor, load_features
from anomsynth.analysis.score import cosine_from_sums, feature_distance, rgb_difference
from anomsynth.analysis.segments import (SamArch, SamSettings, disjoint_masks, load_sam, sam_masks,
                                         segment_mean, superpixel_masks)
from anomsynth.analysis.upsample import JBUStack, load_featup_jbu, upsample
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import resize

SEGMENTERS = ("sam", "superpixel", "none")


@dataclass
class AnalyzerConfig:
    """Settings of the analysis. ``features`` is a registry name (see ``available_features()``)."""

    features: str = "rgb"
    weights: str | None = None  # local weights file for the feature network
    upsample: str = "jbu"  # "jbu" | "bilinear"
    jbu_checkpoint: str | None = None  # FeatUp JBU-stack state dict (else parameter-free JBU)
    segments: str = "superpixel"  # "sam" | "superpixel" | "none"
    sam_checkpoint: str | None = None
    sam_kind: str | SamArch = "vit_b"
    sam_settings: SamSettings = field(default_factory=SamSettings)
    superpixels: int | None = None  # None: about one per 120 pixels, 24 to 300 (see superpixel_count)
    min_segment_area: int | None = None  # pixels; smaller segments are dropped (their pixels keep raw
    # scores); None: H*W / 2500, at least 4
    embedding: str = "tsne"  # "tsne" | "pca" | "none"
    channel_chunk: int = 64
    upsample_rank: int | None = None  # keep the top-r feature directions before upsampling (faster JBU)
    device: str = "cpu"


@dataclass
class AnalysisResult:
    """Everything at the input's size ``(H, W)`` unless said otherwise (numpy arrays)."""

    anomaly: np.ndarray  # (H, W) float32, after the segment mean
    raw_score: np.ndarray  # (H, W) float32, before segments
    segment_ids: np.ndarray  # (H, W) int64, -1 = not in any segment
    rgb_difference: np.ndarray  # (H, W) float32 in [0, 1]
    embedding_input: np.ndarray | None  # (h, w, 3) float32 in [0, 1], feature-grid size
    embedding_edited: np.ndarray | None  # (h, w, 3), same colour scale as embedding_input
    edited_aligned: torch.Tensor  # (3, H, W) the edit resized to the input
    timings: dict[str, float]  # seconds per stage


def orthonormal_span(feats: torch.Tensor, rank: int | None = None) -> torch.Tensor:
    """``(2, C, h, w)`` -> ``(2, r, h, w)``, r = rank <= min(C, 2hw): the pixel features in an
    orthonormal basis of their span. Inner products between any linear combinations of pixels
    are unchanged, so cosine distances after a linear, channel-wise upsampler are exact.
    ``rank`` keeps only the top singular directions (approximate, faster upsampling)."""
    b, c, h, w = feats.shape
    if c <= b * h * w and (rank is None or rank >= c):
        return feats
    x = feats.permute(0, 2, 3, 1).reshape(-1, c).double()  # (2hw, C)
    evals, evecs = torch.linalg.eigh(x.T @ x)  # ascending; eigenvalues = squared singular values
    evals, evecs = evals.flip(0), evecs.flip(1)
    r = int((evals > evals[0] * 1e-12).sum()) if evals[0] > 0 else 1
    r = max(1, min(r, rank)) if rank else r
    y = (x @ evecs[:, :r]).float()
    return y.reshape(b, h, w, r).permute(0, 3, 1, 2).contiguous()


def superpixel_count(height: int, width: int) -> int:
    """Default number of superpixels for an image: about one per 120 pixels, 24 to 300."""
    return int(min(300, max(24, height * width // 120)))


class Analyzer:
    """``Analyzer(config)(input (3, H, W), edited (3, h, w)) -> AnalysisResult``; models load lazily."""

    def __init__(self, config: AnalyzerConfig | None = None, extractor: FeatureExtractor | None = None,
                 sam=None, jbu: JBUStack | None = None):
        self.config = config or AnalyzerConfig()
        if self.config.segments not in SEGMENTERS:
            raise AnomsynthError(f"unknown segments {self.config.segments!r}; choose one of {', '.join(SEGMENTERS)}")
        if self.config.upsample not in ("jbu", "bilinear"):
            raise AnomsynthError(f"unknown upsample {self.config.upsample!r}; choose jbu or bilinear")
        self._extractor, self._sam, self._jbu = extractor, sam, jbu

    @property
    def extractor(self) -> FeatureExtractor:
        if self._extractor is None:
            c = self.config
            self._extractor = load_features(c.features, c.weights, c.device)
        return self._extractor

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

    def segments(self, image: torch.Tensor) -> np.ndarray:
        """Disjoint segment ids ``(H, W)`` of ``image (3, H, W)``."""
        c = self.config
        h, w = image.shape[-2:]
        if c.segments == "none":
            return np.full((h, w), -1, dtype=np.int64)
        if c.segments == "sam":
            masks = sam_masks(image, self.sam, c.sam_settings)
        else:
            masks = superpixel_masks(image, n_segments=c.superpixels or superpixel_count(h, w))
        min_area = c.min_segment_area if c.min_segment_area is not None else max(4, h * w // 2500)
        return disjoint_masks(masks, min_area)

    def score(self, feats: torch.Tensor, guide: torch.Tensor) -> torch.Tensor:
        """Features of both images ``(2, C, h, w)``, guide ``(3, H, W)`` -> raw score ``(H, W)``."""
        c, ex = self.config, self.extractor
        size = tuple(guide.shape[-2:])
        guide2 = guide[None].to(feats).expand(2, -1, -1, -1)
        if ex.distance != "cosine":
            up = upsample(feats, guide2, "bilinear")
            return feature_distance(up[:1], up[1:], ex.distance)[0]
        if self.jbu is not None and c.upsample == "jbu":  # learned: channels mix, no chunks
            up = upsample(feats, guide2, "jbu", upsampler=self.jbu.to(feats.device))
            return feature_distance(up[:1], up[1:])[0]
        dot = torch.zeros(size, device=feats.device)
        na, nb = torch.zeros_like(dot), torch.zeros_like(dot)
        feats = orthonormal_span(feats, c.upsample_rank)  # exact unless upsample_rank is set
        stages = None
        if c.upsample == "jbu" and tuple(feats.shape[-2:]) != size:
            jbu = JBUStack().to(feats.device)
            stages = jbu.stages(tuple(feats.shape[-2:]), guide[None].to(feats))  # shared by all chunks
        for start in range(0, feats.shape[1], c.channel_chunk):
            chunk = feats[:, start:start + c.channel_chunk]
            up = jbu(chunk, guide[None], stages) if stages else upsample(chunk, guide2, c.upsample)
            dot += (up[0] * up[1]).sum(0)
            na += up[0].square().sum(0)
            nb += up[1].square().sum(0)
        return cosine_from_sums(dot, na, nb)

    def __call__(self, image: torch.Tensor, edited: torch.Tensor) -> AnalysisResult:
        for name, t in (("input", image), ("edited", edited)):
            if t.ndim != 3 or t.shape[0] != 3:
                raise AnomsynthError(f"{name} image must be (3, H, W), got {tuple(t.shape)}")
        c, times = self.config, {}
        clock = time.perf_counter()

        def lap(stage):
            nonlocal clock
            now = time.perf_counter()
            times[stage] = now - clock
            clock = now

        image = image.float().clamp(0, 1)
        size = tuple(image.shape[-2:])
        edited = resize(edited.float().clamp(0, 1), size)
        lap("align")
        extractor = self.extractor  # loading counts as its own stage
        lap("load")
        feats = extractor(torch.stack([image, edited]))  # (2, C, h, w)
        lap("features")
        with torch.inference_mode():
            raw = self.score(feats, image.to(feats.device)).float().cpu()
        lap("upsample+score")
        ids = self.segments(image)
        lap("segments")
        anomaly = segment_mean(raw.numpy(), ids).astype(np.float32)
        lap("segment_mean")
        rgb = rgb_difference(image[None], edited[None])[0].numpy().astype(np.float32)
        lap("rgb_difference")
        emb_a = emb_b = None
        if c.embedding != "none":
            emb_a, emb_b = joint_embedding(feats[0], feats[1], method=c.embedding)
        lap("embedding")
        return AnalysisResult(anomaly=anomaly, raw_score=raw.numpy().astype(np.float32), segment_ids=ids,
                              rgb_difference=rgb, embedding_input=emb_a, embedding_edited=emb_b,
                              edited_aligned=edited, timings=times)
