"""An object's own frame: metres on the object -> screen points, and the painting of its parts.

``u`` is metres to the right along the image plane (mirrored when asked), ``v`` metres up from the
object's foot at depth ``item.z``. Every part is painted with the item's class and anomaly index,
hard-edged, on the anomalous layer only (the clean twin never sees it), hazed with distance. The
world's anomalies (:mod:`anomsynth.world.anomalies`) and the novel objects
(:mod:`anomsynth.world.novel_kinds`, :mod:`anomsynth.world.novel_camouflage`) share it.
"""

from __future__ import annotations

import numpy as np

from anomsynth.data.classes import RUGD_ID
from anomsynth.world import canvas as shapes
from anomsynth.world.canvas import Region
from anomsynth.world.layout import World
from anomsynth.world.objects import Item, stroke


class ObjectFrame:
    """An upright object's frame at depth ``item.z``: ``u`` metres right, ``v`` metres up from its foot."""

    def __init__(self, world: World, item: Item, mirror: bool = False):
        self.world, self.item = world, item
        self.s = 1.0 / item.z  # screen units per metre
        self.x, self.yb = world.screen(item.lateral, item.z)
        self.flip = -1.0 if mirror else 1.0
        self.class_id = RUGD_ID[item.kind]
        self.channel = item.seed % 7  # which texture field its grain uses

    def p(self, u: float, v: float) -> tuple[float, float]:
        """Screen point of (u, v)."""
        return self.x + self.flip * u * self.s, self.yb - v * self.s

    def back(self, u: float, v: float, depth: float) -> tuple[float, float]:
        """Screen point ``depth`` metres behind (u, v): for side and top faces in perspective."""
        return self.world.screen(self.item.lateral + self.flip * u, self.item.z + depth, v)

    # -- regions and masks: the novel objects' patterns ----------------------------------------

    def region(self, points, pad: float = 0.0) -> Region:
        """Pixels of the box around screen ``points`` grown by ``pad`` metres."""
        return self.world.canvas.region(*shapes.bbox_of(points, pad * self.s))

    def box(self, u0: float, v0: float, u1: float, v1: float) -> Region:
        """Pixels of the box ``[u0, u1] x [v0, v1]`` in metres."""
        return self.region([self.p(u0, v0), self.p(u1, v1)])

    def uv(self, region: Region) -> tuple[np.ndarray, np.ndarray]:
        """Object coordinates (metres) of a region's pixel centres: u (1, w), v (h, 1)."""
        return self.flip * (region.x - self.x) / self.s, (self.yb - region.y) / self.s

    def paint(self, region: Region, mask: np.ndarray, colour) -> None:
        """Paint ``colour`` ((3,) or (h, w, 3)) where ``mask``, hazed, with the item's class."""
        if region.empty:
            return
        colour = self.world.look.haze(np.clip(np.asarray(colour, np.float32), 0, 1), self.item.z)
        self.world.canvas.paint(region, mask, colour, self.class_id, self.item.anomaly)

    def polygon(self, points, colour) -> None:
        """Fill a polygon given in screen units with a flat colour."""
        region = self.world.canvas.region(*shapes.bbox_of(points))
        if not region.empty:
            self.paint(region, shapes.polygon(region, points), colour)

    def min_radius(self) -> float:
        """Half a pixel, in metres at this depth (thin parts stay visible)."""
        return 0.5 / self.world.canvas.scale / self.s

    # -- parts with grain: the world's anomalies -----------------------------------------------

    def fill(self, points, color, grain: float = 0.06, mask_fn=None, radius: float = 0.0) -> None:
        """Paint the polygon ``points`` (screen units) or ``mask_fn(region)`` within their box."""
        region = self.world.canvas.region(*shapes.bbox_of(points, radius))
        if region.empty:
            return
        mask = mask_fn(region) if mask_fn is not None else shapes.polygon(region, points)
        color = np.asarray(color, np.float32)
        if grain:
            size = max(region.y.shape[0], region.x.shape[1]) / self.world.canvas.scale
            tex = self.world.texture(region, 6.0 / max(size, 1e-3), channel=self.channel)
            color = color[None, None] * (1 + grain * tex)[..., None]
        color = self.world.look.haze(np.clip(color, 0, 1), self.item.z)
        self.world.canvas.paint(region, mask, color, self.class_id, self.item.anomaly)

    def poly(self, uv, color, grain: float = 0.06) -> None:
        self.fill([self.p(u, v) for u, v in uv], color, grain)

    def rect(self, u0, v0, u1, v1, color, grain: float = 0.06) -> None:
        self.poly([(u0, v0), (u1, v0), (u1, v1), (u0, v1)], color, grain)

    def line(self, a, b, width: float, color, grain: float = 0.0) -> None:
        p, q = self.p(*a), self.p(*b)
        r = stroke(self.world, width, self.item.z)
        self.fill([p, q], color, grain, lambda region: shapes.segment(region, p, q, r), r)

    def disk(self, u, v, radius, color, inner: float = 0.0, squash: float = 1.0) -> None:
        cx, cy = self.p(u, v)
        ro, ri = radius * self.s, inner * self.s
        box = [(cx - ro, cy - ro * squash), (cx + ro, cy + ro * squash)]
        if inner:
            self.fill(box, color, 0.0, lambda r: shapes.ring(r, cx, cy, ro, ri))
        else:
            self.fill(box, color, 0.0, lambda r: shapes.ellipse(r, cx, cy, ro, ro * squash))
