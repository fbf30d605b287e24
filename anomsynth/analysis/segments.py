"""Segments of the input image, and the segment-mean refinement of an anomaly map.

Masks come from SAM's automatic mask generator (segment-anything; checkpoints by path) or, offline
and weight-free, from superpixels (scikit-image SLIC or Felzenszwalb). As the authors do, masks are
sorted by area (largest first) and made disjoint (a pixel belongs to the first mask that covers it);
segments smaller than ``min_area`` pixels are dropped; each remaining segment gets the mean score of
its pixels, uncovered pixels keep their raw score.

CPU cost of SAM (measured here on 2 shared CPU cores, see ``benchmarks/bench_analysis.py``): the
image encoder always runs at 1024 px on the long side (vit_b: tens of seconds on CPU), so
``points_per_side`` (number of prompts = its square, default here 16 instead of SAM's 32) and
``max_side`` (the image is downscaled before mask generation; masks are scaled back with nearest
neighbour, which keeps post-processing cheap) are the knobs that matter; ``points_per_batch`` only
trades memory for fewer decoder calls.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from anomsynth.devices import resolve_device
from anomsynth.errors import AnomsynthError
from anomsynth.settings import setting

SAM_KINDS = ("vit_b", "vit_l", "vit_h")


@dataclass(frozen=True)
class SamArch:
    """A custom SAM architecture (e.g. a tiny one for tests), built from segment-anything's classes."""

    embed_dim: int = 768
    depth: int = 12
    num_heads: int = 12
    global_attn_indexes: tuple[int, ...] = (2, 5, 8, 11)
    img_size: int = 1024
    patch_size: int = 16
    window_size: int = 14
    prompt_embed_dim: int = 256
    decoder_mlp_dim: int = 2048


def build_sam(kind: str | SamArch = "vit_b"):
    """An untrained SAM of ``kind`` (``vit_b``/``vit_l``/``vit_h`` via segment-anything's registry,
    or a :class:`SamArch`)."""
    if isinstance(kind, str):
        from segment_anything import sam_model_registry

        if kind not in SAM_KINDS:
            raise AnomsynthError(f"unknown SAM kind {kind!r}; choose one of {', '.join(SAM_KINDS)}")
        return sam_model_registry[kind](checkpoint=None)
    from segment_anything.modeling import ImageEncoderViT, MaskDecoder, PromptEncoder, Sam, TwoWayTransformer

    a = kind
    grid = a.img_size // a.patch_size
    return Sam(
        image_encoder=ImageEncoderViT(
            img_size=a.img_size, patch_size=a.patch_size, embed_dim=a.embed_dim, depth=a.depth,
            num_heads=a.num_heads, mlp_ratio=4, out_chans=a.prompt_embed_dim, qkv_bias=True,
            norm_layer=partial(torch.nn.LayerNorm, eps=1e-6), use_rel_pos=True,
            window_size=a.window_size, global_attn_indexes=tuple(a.global_attn_indexes)),
        prompt_encoder=PromptEncoder(
            embed_dim=a.prompt_embed_dim, image_embedding_size=(grid, grid),
            input_image_size=(a.img_size, a.img_size), mask_in_chans=16),
        mask_decoder=MaskDecoder(
            num_multimask_outputs=3,
            transformer=TwoWayTransformer(depth=2, embedding_dim=a.prompt_embed_dim,
                                          mlp_dim=a.decoder_mlp_dim, num_heads=8),
            transformer_dim=a.prompt_embed_dim, iou_head_depth=3, iou_head_hidden_dim=256),
        pixel_mean=[123.675, 116.28, 103.53], pixel_std=[58.395, 57.12, 57.375],
    ).eval()


def load_sam(checkpoint: str | Path, kind: str | SamArch = "vit_b", device: str = "cpu"):
    """SAM with weights from a local state-dict file (``torch.load(weights_only=True)``, strict), on
    ``device`` (``auto``: :func:`anomsynth.devices.resolve_device`)."""
    device = resolve_device(device)
    path = Path(checkpoint)
    if not path.is_file():
        raise AnomsynthError(
            f"SAM checkpoint not found: {path} (download sam_{kind if isinstance(kind, str) else 'custom'}"
            f" from segment-anything, or use --segments superpixel)"
        )
    sam = build_sam(kind)
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except Exception as error:
        raise AnomsynthError(f"cannot read SAM checkpoint {path} ({type(error).__name__})") from None
    try:
        sam.load_state_dict(state, strict=True)
    except RuntimeError:
        raise AnomsynthError(f"{path} does not match SAM {kind}; pass the matching --sam-kind") from None
    return sam.to(device).eval()


@dataclass
class SamSettings:
    """SAM automatic-mask settings chosen to be bearable on CPU (SAM's own defaults in comments)."""

    points_per_side: int = setting(16, "SAM points per side", min=1, cli="--sam-points")  # SAM's: 32
    points_per_batch: int = 64  # 64
    max_side: int = 512  # the image is downscaled to this long side before mask generation
    pred_iou_thresh: float = 0.86  # 0.88
    stability_score_thresh: float = 0.92  # 0.95
    box_nms_thresh: float = 0.7
    extra: dict = field(default_factory=dict)  # any other SamAutomaticMaskGenerator argument


def _to_uint8_hwc(image: torch.Tensor) -> np.ndarray:
    return image.detach().float().clamp(0, 1).mul(255).round().byte().permute(1, 2, 0).cpu().numpy()


def _downscale(image: torch.Tensor, max_side: int | None) -> torch.Tensor:
    h, w = image.shape[-2:]
    if not max_side or max(h, w) <= max_side:
        return image
    s = max_side / max(h, w)
    size = (max(1, round(h * s)), max(1, round(w * s)))
    return F.interpolate(image[None], size=size, mode="bilinear", antialias=True, align_corners=False)[0]


def _upscale_masks(masks: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    if len(masks) == 0:
        return np.zeros((0, *size), dtype=bool)
    if masks.shape[-2:] == tuple(size):
        return masks
    t = torch.from_numpy(masks.astype(np.uint8))[:, None].float()
    return F.interpolate(t, size=tuple(size), mode="nearest")[:, 0].numpy() > 0.5


def sam_masks(image: torch.Tensor, sam, settings: SamSettings | None = None) -> np.ndarray:
    """SAM automatic masks of ``image (3, H, W)`` in [0, 1] -> ``(N, H, W)`` bool."""
    from segment_anything import SamAutomaticMaskGenerator

    s = settings or SamSettings()
    generator = SamAutomaticMaskGenerator(
        sam, points_per_side=s.points_per_side, points_per_batch=s.points_per_batch,
        pred_iou_thresh=s.pred_iou_thresh, stability_score_thresh=s.stability_score_thresh,
        box_nms_thresh=s.box_nms_thresh, output_mode="binary_mask", **s.extra)
    small = _downscale(image, s.max_side)
    with torch.inference_mode():
        records = generator.generate(_to_uint8_hwc(small))
    h, w = small.shape[-2:]
    masks = np.stack([r["segmentation"] for r in records]) if records else np.zeros((0, h, w), bool)
    return _upscale_masks(masks, tuple(image.shape[-2:]))


def superpixel_labels(image: torch.Tensor, method: str = "slic", n_segments: int = 150,
                      compactness: float = 10.0, scale: float = 100.0) -> np.ndarray:
    """Superpixels of ``image (3, H, W)`` in [0, 1] as one ``(H, W)`` label image (a partition)."""
    from skimage.segmentation import felzenszwalb, slic

    rgb = image.detach().float().clamp(0, 1).permute(1, 2, 0).cpu().numpy().astype(np.float64)
    if method == "slic":
        return slic(rgb, n_segments=n_segments, compactness=compactness, start_label=0, channel_axis=-1)
    if method == "felzenszwalb":
        return felzenszwalb(rgb, scale=scale, sigma=0.8, min_size=20)
    raise AnomsynthError(f"unknown superpixel method {method!r}; choose slic or felzenszwalb")


def superpixel_masks(image: torch.Tensor, method: str = "slic", n_segments: int = 150,
                     compactness: float = 10.0, scale: float = 100.0) -> np.ndarray:
    """Superpixels of ``image (3, H, W)`` in [0, 1] as ``(N, H, W)`` bool masks (they tile the image)."""
    labels = superpixel_labels(image, method, n_segments, compactness, scale)
    ids = np.unique(labels)
    return labels[None] == ids[:, None, None]


def partition_ids(labels: np.ndarray, min_area: int = 0) -> np.ndarray:
    """A label image ``(H, W)`` (a partition) -> segment ids as :func:`disjoint_masks` gives for
    its masks (ranked by area, largest first, ties by label; smaller than ``min_area`` -> -1),
    without building one mask per label."""
    values, inverse, areas = np.unique(labels, return_inverse=True, return_counts=True)
    order = np.argsort(-areas, kind="stable")
    keep = areas[order] >= max(min_area, 1)
    relabel = np.full(len(values), -1, dtype=np.int64)
    relabel[order[keep]] = np.arange(int(keep.sum()))
    return relabel[inverse.reshape(labels.shape)]


def disjoint_masks(masks: np.ndarray | torch.Tensor, min_area: int = 0) -> np.ndarray:
    """Overlapping masks ``(N, H, W)`` bool -> segment ids ``(H, W)`` int64, ``-1`` = uncovered.

    Masks are ranked by area, largest first (ties keep input order); a pixel belongs to the first
    ranked mask covering it; segments with fewer than ``min_area`` pixels *after* this are dropped
    (their pixels become -1). Ids are 0..K-1 in rank order.
    """
    masks = masks.cpu().numpy() if isinstance(masks, torch.Tensor) else np.asarray(masks)
    masks = masks.astype(bool)
    if masks.ndim != 3:
        raise ValueError(f"masks must be (N, H, W), got {masks.shape}")
    n, h, w = masks.shape
    if n == 0:
        return np.full((h, w), -1, dtype=np.int64)
    order = np.argsort(-masks.reshape(n, -1).sum(1), kind="stable")
    ranked = masks[order]
    first = ranked.argmax(0)  # first covering mask in rank order
    covered = ranked.any(0)
    ids = np.where(covered, first, -1).astype(np.int64)
    areas = np.bincount(ids[covered], minlength=n)
    keep = areas >= max(min_area, 1)
    relabel = np.full(n + 1, -1, dtype=np.int64)
    relabel[:-1][keep] = np.arange(int(keep.sum()))
    return relabel[ids]  # index -1 maps to the last entry, -1


def segment_mean(score: np.ndarray | torch.Tensor, segment_ids: np.ndarray | torch.Tensor):
    """Each segment's pixels get the segment's mean score: ``(H, W)``, ``(H, W)`` ids -> ``(H, W)``.
    With ``(L, H, W)`` ids (L segmentations of the same image, e.g. superpixels at several
    scales) the result is the mean over the L levels of each level's segment mean.

    Pixels with id -1 keep their raw score. Returns the type (numpy/torch) of ``score``.
    """
    is_torch = isinstance(score, torch.Tensor)
    s = score.detach().cpu().numpy() if is_torch else np.asarray(score)
    ids = segment_ids.cpu().numpy() if isinstance(segment_ids, torch.Tensor) else np.asarray(segment_ids)
    levels = ids if ids.ndim == s.ndim + 1 else ids[None]
    if levels.shape[1:] != s.shape:
        raise ValueError(f"score {s.shape} and segment ids {ids.shape} differ in shape")
    out = np.mean([_level_mean(s, level) for level in levels], axis=0)
    out = out.astype(s.dtype if np.issubdtype(s.dtype, np.floating) else np.float32)
    return torch.from_numpy(out).to(score.device) if is_torch else out


def _level_mean(score: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """``(H, W)`` scores, one ``(H, W)`` segmentation -> float64 segment means (-1: raw score)."""
    out = score.astype(np.float64).copy()
    valid = ids >= 0
    if valid.any():
        k = int(ids.max()) + 1
        sums = np.bincount(ids[valid], weights=score[valid].astype(np.float64), minlength=k)
        counts = np.bincount(ids[valid], minlength=k)
        out[valid] = (sums / np.maximum(counts, 1))[ids[valid]]
    return out


def superpixel_count(height: int, width: int) -> int:
    """Default number of superpixels for an image: about one per 120 pixels, 24 to 300."""
    return int(min(300, max(24, height * width // 120)))
