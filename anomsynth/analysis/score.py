"""Per-pixel anomaly scores from two aligned images or feature maps (pure functions).

Higher = more changed by the edit = more anomalous.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def cosine_distance_map(feat_a: torch.Tensor, feat_b: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """``1 - cos`` of L2-normalised features: ``(B, C, H, W)`` x2 -> ``(B, H, W)`` in [0, 2]."""
    if feat_a.shape != feat_b.shape:
        raise ValueError(f"feature shapes differ: {tuple(feat_a.shape)} vs {tuple(feat_b.shape)}")
    a = F.normalize(feat_a.float(), dim=1, eps=eps)
    b = F.normalize(feat_b.float(), dim=1, eps=eps)
    return (1.0 - (a * b).sum(1)).clamp(0.0, 2.0)


def euclidean_distance_map(feat_a: torch.Tensor, feat_b: torch.Tensor) -> torch.Tensor:
    """``||a - b||_2`` over channels: ``(B, C, H, W)`` x2 -> ``(B, H, W)``."""
    if feat_a.shape != feat_b.shape:
        raise ValueError(f"feature shapes differ: {tuple(feat_a.shape)} vs {tuple(feat_b.shape)}")
    return (feat_a.float() - feat_b.float()).square().sum(1).sqrt()


def rgb_difference(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Euclidean RGB distance ``||a - b||_2 / sqrt(3)``: ``(B, 3, H, W)`` x2 in [0, 1] -> ``(B, H, W)`` in [0, 1]."""
    if a.shape != b.shape:
        raise ValueError(f"image shapes differ: {tuple(a.shape)} vs {tuple(b.shape)}")
    return (a.float() - b.float()).square().sum(1).sqrt() / np.sqrt(3.0)


def ssim_map(a: torch.Tensor, b: torch.Tensor, win_size: int = 7) -> torch.Tensor:
    """``1 - SSIM`` full map (scikit-image, colour channels averaged): ``(B, 3, H, W)`` x2 -> ``(B, H, W)``.

    The window shrinks (odd, >= 3) for images smaller than ``win_size``.
    """
    from skimage.metrics import structural_similarity

    if a.shape != b.shape:
        raise ValueError(f"image shapes differ: {tuple(a.shape)} vs {tuple(b.shape)}")
    win = min(win_size, *a.shape[-2:])
    win = max(3, win - (1 - win % 2))
    out = []
    for x, y in zip(a.detach().float().cpu().numpy(), b.detach().float().cpu().numpy()):
        _, full = structural_similarity(x, y, data_range=1.0, channel_axis=0, win_size=win, full=True)
        out.append(1.0 - full.mean(0))
    return torch.from_numpy(np.stack(out).astype(np.float32))


DISTANCES = {"cosine": cosine_distance_map, "euclidean": euclidean_distance_map, "ssim": ssim_map}


def feature_distance(feat_a: torch.Tensor, feat_b: torch.Tensor, kind: str = "cosine") -> torch.Tensor:
    """Dispatch on an extractor's ``distance`` name: ``(B, C, H, W)`` x2 -> ``(B, H, W)``."""
    return DISTANCES[kind](feat_a, feat_b)


def flag_threshold(anomaly: np.ndarray) -> float:
    """The default threshold for *flagged* pixels of an anomaly map ``(H, W)`` (the pixels the app's
    Inpaint button and ``inpaint --mask MAP.npy`` fill): half the map's maximum."""
    return 0.5 * float(np.max(anomaly))


def hottest_segment_share(anomaly: np.ndarray, segment_ids: np.ndarray, mask: np.ndarray) -> float:
    """Share of anomalous pixels (``mask (H, W)`` bool) in the segment where ``anomaly (H, W)``
    peaks (``segment_ids (H, W)`` int, -1 = no segment): "is the hottest segment on the
    anomaly" (a hit when above 0.5). Without any segment: whether the hottest pixel is anomalous."""
    if not (segment_ids >= 0).any():
        return float(mask.flat[int(np.argmax(anomaly))])
    score = np.where(segment_ids >= 0, anomaly, -np.inf)
    hottest = segment_ids == segment_ids[np.unravel_index(np.argmax(score), score.shape)]
    return float((mask & hottest).sum() / hottest.sum())


def cosine_from_sums(dot: torch.Tensor, norm_a_sq: torch.Tensor, norm_b_sq: torch.Tensor,
                     eps: float = 1e-8) -> torch.Tensor:
    """``1 - cos`` from per-pixel sums accumulated over channel chunks: ``sum a*b``, ``sum a^2``,
    ``sum b^2`` (each ``(..., H, W)``) -> ``(..., H, W)``; equals :func:`cosine_distance_map`."""
    denom = norm_a_sq.sqrt().clamp_min(eps) * norm_b_sq.sqrt().clamp_min(eps)
    return (1.0 - dot / denom).clamp(0.0, 2.0)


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
