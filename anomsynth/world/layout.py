"""Scene geometry: the camera, the trail, and the world context the painters share.

Camera: pinhole with focal length 1 (scene unit), looking level; horizon at screen row ``y = h``.
A ground point ``(X lateral, Z forward)`` in metres projects to ``x = cx + X / Z``,
``y = h + cam_height / Z``; a point ``height`` metres up to ``y = h + (cam_height - height) / Z``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from anomsynth.world.canvas import Canvas, Region
from anomsynth.world.noise import Noise
from anomsynth.world.palette import Look


@dataclass
class Trail:
    """A path on the ground: centre ``X_c(Z)``, half-width ``half_width`` metres."""

    present: bool
    offset: float
    slope: float
    curve: float
    half_width: float
    material: str  # a RUGD class name
    wiggle: float
    centre_strip: bool  # a grass strip between two wheel tracks

    def centre(self, z):
        """Lateral centre (metres) at forward distance ``z`` (array or float)."""
        return self.offset + self.slope * z + self.curve * z * z + self.wiggle * np.sin(z * 0.15)


@dataclass
class World:
    """Everything a painter needs: the canvas, noise, camera, look and trail."""

    canvas: Canvas
    noise: Noise
    look: Look
    trail: Trail
    horizon: float  # screen row of the horizon, scene units
    cam_height: float  # metres
    kind: str  # forest, meadow, park, creek

    @property
    def cx(self) -> float:
        return self.canvas.aspect / 2

    def screen(self, lateral: float, z: float, height: float = 0.0) -> tuple[float, float]:
        """Screen position ``(x, y)`` of a point ``height`` m above the ground point (X, Z)."""
        return self.cx + lateral / z, self.horizon + (self.cam_height - height) / z

    def lateral_at(self, x: float, z: float) -> float:
        """Lateral position (metres) at depth ``z`` that projects to screen column ``x``."""
        return (x - self.cx) * z

    def texture(self, region: Region, frequency: float, channel: int = 0, gain: float = 0.5,
                stretch: tuple[float, float] = (1.0, 1.0)) -> np.ndarray:
        """(h, w) fBm in [-1, 1] over the region, about ``frequency`` cycles per scene unit.

        Slices one of a few full-frame fields (octave-spaced frequencies, computed on first use);
        ``stretch != (1, 1)`` gives vertical streaks (bark, wood grain). ``gain`` is ignored.
        """
        frequency = min(max(frequency, 1.0), self.canvas.scale / 2)
        level = int(np.clip(np.rint(np.log2(frequency)), 0, 8))
        key = (level, stretch != (1.0, 1.0), channel % 2)
        field = self._fields.get(key)
        if field is None:
            c = self.canvas
            sx, sy = (1.0, 0.15) if key[1] else (1.0, 1.0)
            field = self.noise.fractal(c.xs * sx, c.ys * sy, 2.0**level, 2, 0.5, 30 + level * 2 + key[2])
            self._fields[key] = field
        return field[region.rows, region.cols]

    def __post_init__(self):
        self._fields: dict = {}
