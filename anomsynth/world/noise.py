"""Value noise and fractal (fBm) noise on arbitrary coordinates, vectorised numpy.

Coordinates are in scene units (1 unit = image height), so a scene looks the same at any
resolution; finer octaves are added only where the pixel grid can show them.
"""

from __future__ import annotations

import numpy as np

TABLE_SIZE = 256  # lattice period; a power of two so that wrapping is a bit mask


class Noise:
    """A random lattice; ``value(x, y)`` interpolates it smoothly (values in [0, 1])."""

    def __init__(self, rng: np.random.Generator):
        self.table = rng.random((TABLE_SIZE, TABLE_SIZE), dtype=np.float32)
        self.offsets = rng.random((16, 2)) * TABLE_SIZE  # decorrelates octaves and channels

    def value(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Smooth value noise at broadcastable coordinate arrays ``x``, ``y`` -> same shape, [0, 1]."""
        x, y = np.asarray(x, np.float32), np.asarray(y, np.float32)
        if x.ndim == 2 and y.ndim == 2 and x.shape[0] == 1 and y.shape[1] == 1:
            return self._grid(x[0], y[:, 0])
        x, y = np.broadcast_arrays(np.asarray(x, np.float32), np.asarray(y, np.float32))
        x0, y0 = np.floor(x), np.floor(y)
        fx, fy = x - x0, y - y0
        fx = fx * fx * (3 - 2 * fx)
        fy = fy * fy * (3 - 2 * fy)
        mask = TABLE_SIZE - 1
        ix, iy = x0.astype(np.int64) & mask, y0.astype(np.int64) & mask
        jx, jy = (ix + 1) & mask, (iy + 1) & mask
        t = self.table
        top = t[iy, ix] + (t[iy, jx] - t[iy, ix]) * fx
        bottom = t[jy, ix] + (t[jy, jx] - t[jy, ix]) * fx
        return top + (bottom - top) * fy

    def _grid(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Value noise on the grid ``y`` (H,) x ``x`` (W,) -> (H, W): rows first, then columns."""
        mask = TABLE_SIZE - 1
        x0, y0 = np.floor(x), np.floor(y)
        fx, fy = x - x0, y - y0
        fx = fx * fx * (3 - 2 * fx)
        fy = (fy * fy * (3 - 2 * fy))[:, None]
        ix, iy = x0.astype(np.int64) & mask, y0.astype(np.int64) & mask
        rows = self.table[iy] * (1 - fy) + self.table[(iy + 1) & mask] * fy  # (H, TABLE)
        return rows[:, ix] * (1 - fx) + rows[:, (ix + 1) & mask] * fx

    def fractal(
        self,
        x: np.ndarray,
        y: np.ndarray,
        frequency: float,
        octaves: int,
        gain: float = 0.5,
        channel: int = 0,
    ) -> np.ndarray:
        """fBm: sum of ``octaves`` value-noise octaves from ``frequency`` up, doubling; -> [-1, 1]."""
        total, norm, amplitude = 0.0, 0.0, 1.0
        for octave in range(max(1, octaves)):
            ox, oy = self.offsets[(channel * 5 + octave) % len(self.offsets)]
            f = frequency * 2.0**octave
            total = total + amplitude * self.value(x * f + ox, y * f + oy)
            norm += amplitude
            amplitude *= gain
        return (total / norm) * 2.0 - 1.0


def octaves_for(frequency: float, pixels_per_unit: float, most: int = 6) -> int:
    """How many doubling octaves from ``frequency`` stay below about half a cycle per pixel."""
    count = 1
    while count < most and frequency * 2.0**count < pixels_per_unit * 0.5:
        count += 1
    return count
