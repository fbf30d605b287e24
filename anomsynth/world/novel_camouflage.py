"""Novel kinds that hide in the scene or have no fixed outline: camouflage and amorphous blobs.

Camouflage: the scene's own colours or texture on an unnatural shape or pattern (a checkerboard
mat, a perfectly geometric rock-grey cube, a star of foliage). Blobs: opaque foam and smoke.
Same contract as :mod:`anomsynth.world.novel_kinds`.
"""

from __future__ import annotations

import numpy as np

from anomsynth.world import canvas as shapes
from anomsynth.world.layout import World
from anomsynth.world.novel_parts import ROCK_GREYS, choose, described, ground_coordinates, scene_colours
from anomsynth.world.object_frame import ObjectFrame
from anomsynth.world.objects import Item
from anomsynth.world.palette import jitter


def paint_checker_mat(world: World, item: Item) -> dict:
    """Camouflage: a flat mat on the ground, a checkerboard in two of the scene's own colours."""
    rng = np.random.default_rng(item.seed)
    side, angle = item.params["extent"], rng.uniform(0, np.pi / 2)
    corners = [world.screen(item.lateral + a * side * 0.71, max(item.z + c * side * 0.71, 0.5))
               for a, c in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    region = world.canvas.region(*shapes.bbox_of(corners))
    if region.empty:
        return described("checkerboard", "camouflage", "checkerboard", [])
    a, c, below = ground_coordinates(world, region, item, angle)
    mask = (np.abs(a) <= side / 2) & (np.abs(c) <= side / 2) & below
    palette = scene_colours(world, rng)
    first = int(rng.integers(len(palette)))
    second = (first + 1 + int(rng.integers(len(palette) - 1))) % len(palette)
    cell = side / rng.uniform(4, 9)
    checker = (np.floor(a / cell) + np.floor(c / cell)) % 2 == 0
    ObjectFrame(world, item).paint(region, mask, choose(checker, palette[first], palette[second]))
    return described("checkerboard", "camouflage", "checkerboard", ["scene colours"])


def paint_stone_cube(world: World, item: Item) -> dict:
    """Camouflage: a perfectly geometric cube or pyramid in rock grey, flat faces, no texture."""
    rng = np.random.default_rng(item.seed)
    b = ObjectFrame(world, item, mirror=item.lateral > 0)
    grey = jitter(rng, ROCK_GREYS[rng.integers(len(ROCK_GREYS))], 0.06)
    a = item.params["extent"] * rng.uniform(0.6, 0.85)
    if rng.random() < 0.6:
        b.polygon([b.p(a / 2, 0), b.back(a / 2, 0, a), b.back(a / 2, a, a), b.p(a / 2, a)], grey * 0.7)
        if world.cam_height > a:
            b.polygon([b.p(-a / 2, a), b.p(a / 2, a), b.back(a / 2, a, a), b.back(-a / 2, a, a)], grey * 1.25)
        b.polygon([b.p(-a / 2, 0), b.p(a / 2, 0), b.p(a / 2, a), b.p(-a / 2, a)], grey)
        return described("cube", "camouflage", "flat faces", ["rock grey"])
    apex, split = b.p(a * 0.05, a * 1.1), b.p(a * rng.uniform(-0.1, 0.25), 0)
    b.polygon([b.p(-a / 2, 0), split, apex], grey * 1.1)
    b.polygon([split, b.p(a / 2, 0), apex], grey * 0.7)
    return described("pyramid", "camouflage", "flat faces", ["rock grey"])


def blob_height(u, v, centres, radii) -> np.ndarray:
    """Height field of a union of spheres: max over circles of sqrt(1 - d^2 / r^2), 0 outside."""
    height = np.zeros(np.broadcast(u, v).shape, np.float32)
    for (cu, cv), r in zip(centres, radii):
        height = np.maximum(height, np.sqrt(np.clip(1 - ((u - cu) ** 2 + (v - cv) ** 2) / r**2, 0, 1)))
    return height


def paint_blob(world: World, item: Item, centres, radii, colour) -> None:
    b = ObjectFrame(world, item)
    top = max(cv + r for (_, cv), r in zip(centres, radii))
    left = min(cu - r for (cu, _), r in zip(centres, radii))
    right = max(cu + r for (cu, _), r in zip(centres, radii))
    region = b.box(left, 0, right, top)
    u, v = b.uv(region)
    height = blob_height(u, v, centres, radii)
    b.paint(region, (height > 0) & (v >= 0), colour[None, None] * (0.72 + 0.28 * height)[..., None])


def paint_foam(world: World, item: Item) -> dict:
    """A heap of white foam: a lumpy union of bubbles, opaque, smoothly shaded."""
    rng = np.random.default_rng(item.seed)
    e = item.params["extent"]
    n = int(rng.integers(6, 13))
    radii = list(e * rng.uniform(0.1, 0.25, n))
    centres = [(float(rng.normal(0, e * 0.22)), float(abs(rng.normal(0, e * 0.12)) + r * 0.6)) for r in radii]
    paint_blob(world, item, centres, radii, jitter(rng, (0.95, 0.95, 0.93), 0.03))
    return described("foam", "saturated", "smooth bubbles", ["white"])


def paint_smoke(world: World, item: Item) -> dict:
    """An opaque grey-white smoke column rising from the ground, widening upward."""
    rng = np.random.default_rng(item.seed)
    e = item.params["extent"]
    n, drift = int(rng.integers(6, 11)), rng.uniform(-0.4, 0.4)
    centres, radii = [], []
    for k in range(n):
        t = k / (n - 1)
        radii.append(e * (0.06 + 0.16 * t) * rng.uniform(0.85, 1.15))
        centres.append((drift * e * t * t + rng.normal(0, 0.03 * e), e * (0.05 + 0.8 * t)))
    grey = jitter(rng, (0.75, 0.75, 0.76), 0.1)
    paint_blob(world, item, centres, radii, grey)
    return described("smoke", "neutral", "smooth bubbles", ["grey"])


def paint_star(world: World, item: Item) -> dict:
    """Camouflage: an upright star or crescent cut out of foliage colour and texture."""
    rng = np.random.default_rng(item.seed)
    b = ObjectFrame(world, item)
    outer = item.params["extent"] / 2
    region = b.box(-outer, 0, outer, 2 * outer)
    u, v = b.uv(region)
    if rng.random() < 0.6:
        n, inner = int(rng.integers(5, 8)), outer * rng.uniform(0.38, 0.55)
        phase = rng.uniform(0, 2 * np.pi)
        points = []
        for k in range(2 * n):
            radius, angle = (outer if k % 2 == 0 else inner), phase + np.pi * k / n
            points.append(b.p(radius * np.cos(angle), outer + radius * np.sin(angle)))
        mask, style = shapes.polygon(region, points), "star"
    else:
        shift = outer * rng.uniform(0.35, 0.6)
        mask = (u**2 + (v - outer) ** 2 <= outer**2) & ((u - shift) ** 2 + (v - outer) ** 2 > (outer * 0.85) ** 2)
        style = "crescent"
    base = scene_colours(world, rng)[2 + int(rng.integers(2))]
    clumps = world.texture(region, 3.0 / max(outer * b.s, 1e-3), channel=int(rng.integers(8)))
    b.paint(region, mask, base[None, None] * (0.8 + 0.35 * clumps)[..., None])
    return described(style, "camouflage", "foliage texture", ["foliage"])
