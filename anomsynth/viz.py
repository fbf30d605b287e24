"""Pictures of analysis results: pure functions returning ``(H, W, 3)`` uint8 arrays.

Images may come as ``(3, H, W)`` tensors in [0, 1] or ``(H, W, 3)`` arrays (uint8 or float in
[0, 1]); everything returned is ``(H, W, 3)`` uint8. :func:`save_png` writes one with PIL.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from PIL import Image


def to_uint8(image) -> np.ndarray:
    """``(3, H, W)`` tensor / ``(H, W, 3)`` or ``(H, W)`` array -> ``(H, W, 3)`` uint8."""
    if isinstance(image, torch.Tensor):
        image = image.detach().float().cpu().numpy()
        if image.ndim == 3 and image.shape[0] in (1, 3):
            image = image.transpose(1, 2, 0)
    a = np.asarray(image)
    if a.ndim == 2:
        a = a[..., None]
    if a.shape[-1] == 1:
        a = np.repeat(a, 3, axis=-1)
    if a.dtype != np.uint8:
        a = np.round(np.clip(a.astype(np.float64), 0.0, 1.0) * 255).astype(np.uint8)
    return np.ascontiguousarray(a[..., :3])


def heatmap(values, vmin: float | None = None, vmax: float | None = None, cmap: str = "inferno") -> np.ndarray:
    """Scalar map ``(H, W)`` -> ``(H, W, 3)`` uint8 via a matplotlib colormap.

    ``vmin``/``vmax`` default to the map's min and max; NaN shows as the colormap's low end.
    """
    import matplotlib

    v = values.detach().float().cpu().numpy() if isinstance(values, torch.Tensor) else np.asarray(values, np.float64)
    lo = np.nanmin(v) if vmin is None else vmin
    hi = np.nanmax(v) if vmax is None else vmax
    t = np.nan_to_num((v - lo) / (hi - lo) if hi > lo else np.zeros_like(v, dtype=np.float64))
    rgba = matplotlib.colormaps[cmap](np.clip(t, 0, 1))
    return np.round(rgba[..., :3] * 255).astype(np.uint8)


def overlay(image, heat: np.ndarray, alpha: float = 0.5) -> np.ndarray:
    """Blend a ``(H, W, 3)`` uint8 heatmap onto an image of the same size: ``(1-alpha)*image + alpha*heat``."""
    base = to_uint8(image).astype(np.float32)
    if base.shape != heat.shape:
        raise ValueError(f"image {base.shape} and heatmap {heat.shape} differ in size")
    return np.round((1 - alpha) * base + alpha * heat.astype(np.float32)).astype(np.uint8)


def segment_boundaries(image, segment_ids: np.ndarray, color=(255, 255, 0)) -> np.ndarray:
    """Draw the boundaries between segments (``(H, W)`` int ids, -1 uncovered) on an image;
    uncovered pixels are darkened."""
    from skimage.segmentation import find_boundaries

    ids = np.asarray(segment_ids)
    out = to_uint8(image).copy()
    out[ids < 0] = (out[ids < 0] * 0.4).astype(np.uint8)
    out[find_boundaries(ids + 1, mode="inner", background=0)] = color  # -1 -> background
    return out


def side_by_side(*images, gap: int = 4, fill: int = 255) -> np.ndarray:
    """Panels in one row, each padded at the bottom to the tallest, ``gap`` px apart."""
    panels = [to_uint8(im) for im in images]
    h = max(p.shape[0] for p in panels)
    cols = []
    for i, p in enumerate(panels):
        if p.shape[0] < h:
            p = np.concatenate([p, np.full((h - p.shape[0], p.shape[1], 3), fill, np.uint8)])
        cols.append(p)
        if i < len(panels) - 1 and gap:
            cols.append(np.full((h, gap, 3), fill, np.uint8))
    return np.concatenate(cols, axis=1)


def grid(rows: list[list], gap: int = 4, fill: int = 255) -> np.ndarray:
    """Rows of panels (:func:`side_by_side` each), stacked, rows padded on the right to the widest."""
    lines = [side_by_side(*r, gap=gap, fill=fill) for r in rows]
    w = max(line.shape[1] for line in lines)
    out = []
    for i, line in enumerate(lines):
        if line.shape[1] < w:
            line = np.concatenate([line, np.full((line.shape[0], w - line.shape[1], 3), fill, np.uint8)], axis=1)
        out.append(line)
        if i < len(lines) - 1 and gap:
            out.append(np.full((gap, w, 3), fill, np.uint8))
    return np.concatenate(out, axis=0)


def resize_nearest(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``(h, w, 3)`` uint8 -> ``(H, W, 3)`` with nearest neighbour (for small feature-grid pictures)."""
    return np.asarray(Image.fromarray(to_uint8(image)).resize((size[1], size[0]), Image.NEAREST))


def save_png(array: np.ndarray, path: str | Path) -> Path:
    """Write an ``(H, W, 3)`` uint8 array; creates the folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(to_uint8(array)).save(path)
    return path


OUT_OF_DOMAIN_MARK = ("OUT OF DOMAIN: this map means nothing", "OUT OF DOMAIN", "OOD")


def mark(picture: np.ndarray, texts=OUT_OF_DOMAIN_MARK, color=(214, 39, 40)) -> np.ndarray:
    """``picture`` (H, W, 3) uint8, same size, with a band burned in across its top (white text on
    ``color``) so a copy that leaves the tool keeps the warning: the first of ``texts`` that fits
    the width at a legible size (fonts from a tenth of the height down to 7 pixels)."""
    from PIL import ImageDraw, ImageFont

    image = Image.fromarray(to_uint8(picture))
    draw = ImageDraw.Draw(image)
    largest = max(7, min(image.height // 10, 28))
    for text in texts:
        fits = [s for s in range(largest, 6, -1)
                if draw.textlength(text, font=ImageFont.load_default(size=s)) <= image.width - 4]
        if fits:
            break
    size = fits[0] if fits else 7
    draw.rectangle((0, 0, image.width, size + 4), fill=color)
    draw.text((2, 1), text, fill=(255, 255, 255), font=ImageFont.load_default(size=size))
    return np.asarray(image)
