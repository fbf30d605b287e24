"""Feature maps shown as colour: a joint 3-D embedding (t-SNE or PCA) of two images' features.

Both maps' pixel features are embedded together, so equal colours mean similar features across the
two images; each of the 3 output channels is min-max scaled over both images.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def _pixels(feat: torch.Tensor) -> np.ndarray:
    return feat.detach().float().cpu().reshape(feat.shape[0], -1).T.numpy()  # (h*w, C)


def _scale_joint(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    both = np.concatenate([a, b])
    lo, hi = both.min(0), both.max(0)
    span = np.where(hi - lo > 1e-12, hi - lo, 1.0)
    return ((a - lo) / span).astype(np.float32), ((b - lo) / span).astype(np.float32)


def joint_embedding(feat_a: torch.Tensor, feat_b: torch.Tensor, method: str = "pca",
                    max_points: int = 300, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Two feature maps ``(C, h, w)`` -> two ``(h, w, 3)`` float32 images in [0, 1].

    ``method="pca"``: all pixels, 3 principal components of both maps (fast).
    ``method="tsne"``: sklearn TSNE (3 components, exact, cosine distance as in the score, 500
    iterations: sklearn spends the first 250 in early exaggeration) on at most ``max_points``
    pixels drawn from both maps; every pixel then takes the embedding of its nearest sampled pixel.
    """
    if feat_a.shape != feat_b.shape or feat_a.ndim != 3:
        raise ValueError(f"expected two (C, h, w) maps of one shape, got {tuple(feat_a.shape)}, {tuple(feat_b.shape)}")
    _, h, w = feat_a.shape
    x = np.concatenate([_pixels(feat_a), _pixels(feat_b)]).astype(np.float32)  # (2hw, C)
    n = len(x)
    if method == "pca":
        from sklearn.decomposition import PCA

        k = min(3, x.shape[1], n)
        y = PCA(n_components=k, random_state=seed).fit_transform(x)
    elif method == "tsne":
        from sklearn.manifold import TSNE
        from sklearn.neighbors import NearestNeighbors

        rng = np.random.default_rng(seed)
        idx = np.sort(rng.choice(n, size=min(max_points, n), replace=False))
        sample = x[idx]
        perplexity = float(min(30.0, max(2.0, (len(sample) - 1) / 3.0)))
        # exact t-SNE: for a few hundred points it is ~10x faster than 3-D Barnes-Hut (octree)
        emb = TSNE(n_components=3, perplexity=perplexity, init="pca", random_state=seed, metric="cosine",
                   max_iter=500, method="exact").fit_transform(sample)
        if len(idx) < n:
            nearest = NearestNeighbors(n_neighbors=1).fit(sample).kneighbors(x, return_distance=False)[:, 0]
            y = emb[nearest]
        else:
            y = emb
    else:
        raise ValueError(f"unknown embedding method {method!r}; choose tsne or pca")
    if y.shape[1] < 3:
        y = np.concatenate([y, np.zeros((n, 3 - y.shape[1]), y.dtype)], axis=1)
    a, b = _scale_joint(y[: h * w], y[h * w:])
    return a.reshape(h, w, 3), b.reshape(h, w, 3)


def joint_features(feats: dict[str, torch.Tensor], size: tuple[int, int]) -> torch.Tensor:
    """What the feature view embeds: each space's ``(2, C, h, w)`` features at the grid ``size``
    (one space: its own grid), every channel standardised over both images, each space scaled
    by 1 / sqrt(C) so that spaces weigh alike, concatenated -> ``(2, sum C, h', w')``."""
    if len(feats) == 1:
        return next(iter(feats.values()))
    parts = []
    for f in feats.values():
        f = f.float()
        if tuple(f.shape[-2:]) != size:
            f = F.interpolate(f, size=size, mode="bilinear", align_corners=False)
        mean, std = f.mean(dim=(0, 2, 3), keepdim=True), f.std(dim=(0, 2, 3), keepdim=True).clamp_min(1e-6)
        parts.append((f - mean) / std / np.sqrt(f.shape[1]))
    return torch.cat(parts, dim=1)
