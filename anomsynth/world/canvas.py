"""A two-layer canvas (scene with anomalies + its clean twin) and hard-edged shape masks.

Scene coordinates: ``y`` in [0, 1] from the top, ``x`` in [0, W / H]; one unit = the image height.
Shapes are evaluated at pixel centres without antialiasing, so every pixel has exactly one owner.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Region:
    """The pixel rectangle of a shape's bounding box and its pixel-centre coordinates."""

    rows: slice
    cols: slice
    y: np.ndarray  # (h, 1) scene units
    x: np.ndarray  # (1, w) scene units

    @property
    def empty(self) -> bool:
        return self.y.size == 0 or self.x.size == 0


class Canvas:
    """``image``/``label`` get every object; ``clean``/``clean_label`` skip the anomalies.

    ``owner`` (H, W) int16 holds the index of the anomaly that a pixel shows, or -1.
    """

    def __init__(self, height: int, width: int):
        self.height, self.width = height, width
        self.scale = float(height)  # pixels per scene unit
        self.aspect = width / height
        self.image = np.zeros((height, width, 3), np.float32)
        self.label = np.zeros((height, width), np.uint8)
        self.clean = self.image.copy()
        self.clean_label = self.label.copy()
        self.owner = np.full((height, width), -1, np.int16)
        self.ys = ((np.arange(height, dtype=np.float32) + 0.5) / self.scale)[:, None]  # (H, 1)
        self.xs = ((np.arange(width, dtype=np.float32) + 0.5) / self.scale)[None, :]  # (1, W)

    def region(self, x0: float, y0: float, x1: float, y1: float) -> Region:
        """Pixels whose centres may fall in the box ``[x0, x1] x [y0, y1]`` (scene units)."""
        s = self.scale
        r0 = int(np.clip(np.floor(y0 * s), 0, self.height))
        r1 = int(np.clip(np.ceil(y1 * s) + 1, 0, self.height))
        c0 = int(np.clip(np.floor(x0 * s), 0, self.width))
        c1 = int(np.clip(np.ceil(x1 * s) + 1, 0, self.width))
        rows, cols = slice(r0, max(r0, r1)), slice(c0, max(c0, c1))
        return Region(rows, cols, self.ys[rows], self.xs[:, cols])

    def paint(self, region: Region, mask: np.ndarray, color: np.ndarray, class_id,
              anomaly: int | None = None) -> None:
        """Paint ``color`` ((h, w, 3) or (3,)) with ``class_id`` (int or (h, w)) where ``mask``.

        ``anomaly`` is the anomaly's index: it is drawn on the anomalous layer only.
        """
        if region.empty:
            return
        mask = np.broadcast_to(mask, (region.y.shape[0], region.x.shape[1]))
        if not mask.any():
            return
        color = np.broadcast_to(np.asarray(color, np.float32), mask.shape + (3,))
        class_id = np.broadcast_to(np.asarray(class_id, np.uint8), mask.shape)
        window = (region.rows, region.cols)
        layers = [(self.image, self.label)]
        if anomaly is None:
            layers.append((self.clean, self.clean_label))
        for image, label in layers:
            image[window][mask] = color[mask]
            label[window][mask] = class_id[mask]
        self.owner[window][mask] = -1 if anomaly is None else anomaly


# --- shape masks: functions of a Region's (h, 1) y and (1, w) x, returning (h, w) bool ---


def ellipse(r: Region, cx: float, cy: float, rx: float, ry: float, edge: np.ndarray | float = 0.0):
    """Filled ellipse; ``edge`` (h, w) perturbs the boundary (ragged foliage)."""
    d = ((r.x - cx) / max(rx, 1e-6)) ** 2 + ((r.y - cy) / max(ry, 1e-6)) ** 2
    return d <= 1.0 + edge


def rectangle(r: Region, x0: float, y0: float, x1: float, y1: float):
    """Axis-aligned filled rectangle."""
    return (r.x >= x0) & (r.x <= x1) & (r.y >= y0) & (r.y <= y1)


def segment(r: Region, p: tuple[float, float], q: tuple[float, float], radius: float):
    """Capsule of ``radius`` around the segment from ``p = (x, y)`` to ``q``."""
    px, py = p
    dx, dy = q[0] - px, q[1] - py
    length2 = max(dx * dx + dy * dy, 1e-12)
    t = np.clip(((r.x - px) * dx + (r.y - py) * dy) / length2, 0.0, 1.0)
    return (r.x - px - t * dx) ** 2 + (r.y - py - t * dy) ** 2 <= radius * radius


def ring(r: Region, cx: float, cy: float, outer: float, inner: float):
    """Annulus (a wheel's tyre)."""
    d = (r.x - cx) ** 2 + (r.y - cy) ** 2
    return (d <= outer * outer) & (d >= inner * inner)


def polygon(r: Region, points: list[tuple[float, float]]):
    """Filled simple polygon (even-odd rule) with vertices ``[(x, y), ...]``."""
    inside = np.zeros((r.y.shape[0], r.x.shape[1]), bool)
    n = len(points)
    for i in range(n):
        (xa, ya), (xb, yb) = points[i], points[(i + 1) % n]
        if ya == yb:
            continue
        crosses = (r.y >= min(ya, yb)) & (r.y < max(ya, yb))  # (h, 1)
        x_at = xa + (r.y - ya) * (xb - xa) / (yb - ya)  # (h, 1)
        inside ^= crosses & (r.x < x_at)
    return inside


def bbox_of(points: list[tuple[float, float]], pad: float = 0.0) -> tuple[float, float, float, float]:
    """``(x0, y0, x1, y1)`` of a point list, grown by ``pad``."""
    xs, ys = [p[0] for p in points], [p[1] for p in points]
    return min(xs) - pad, min(ys) - pad, max(xs) + pad, max(ys) + pad
