"""In-distribution props standing on the ground: trees, bushes, rocks, logs, fences, poles, signs.

Each painter takes the world and an :class:`Item` (kind, ground position, seed) and draws with
hard edges; its own random choices come from ``item.seed`` only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from anomsynth.data.classes import RUGD_ID
from anomsynth.world import canvas as shapes
from anomsynth.world.layout import World
from anomsynth.world.palette import FOLIAGE, WOOD, jitter


@dataclass
class Item:
    """Something standing at lateral ``lateral`` m, depth ``z`` m; ``anomaly`` = its index or None."""

    kind: str
    lateral: float
    z: float
    seed: int
    anomaly: int | None = None
    params: dict = field(default_factory=dict)


def stroke(world: World, metres: float, z: float) -> float:
    """Screen radius of a stroke ``metres`` wide at depth ``z``, at least ~half a pixel."""
    return max(metres / z / 2, 0.5 / world.canvas.scale)


def foliage(world: World, rng: np.random.Generator) -> np.ndarray:
    palette = FOLIAGE[world.look.season]
    return jitter(rng, palette[rng.integers(len(palette))], 0.12)


def paint_blobs(world: World, item: Item, rng, centres, radii, color, class_id, ragged=0.35,
                ground: float | None = None, anomaly=None) -> None:
    """Union of ragged ellipses (centres/radii in screen units), textured foliage-style."""
    pad = max(r[0] for r in radii) * (1 + ragged), max(r[1] for r in radii) * (1 + ragged)
    xs = [cx for cx, _ in centres]
    ys = [cy for _, cy in centres]
    region = world.canvas.region(min(xs) - pad[0], min(ys) - pad[1], max(xs) + pad[0],
                                 max(ys) + pad[1])
    if region.empty:
        return
    size = max(max(r) for r in radii)
    d = np.full((region.y.shape[0], region.x.shape[1]), np.inf, np.float32)
    for (cx, cy), (rx, ry) in zip(centres, radii):
        d = np.minimum(d, ((region.x - cx) / rx) ** 2 + ((region.y - cy) / ry) ** 2)
    channel = int(rng.integers(8))
    edge = world.texture(region, 6.0 / size, channel=channel, gain=0.6)
    mask = d <= 1.0 + ragged * edge
    if ground is not None:
        mask &= region.y <= ground
    clumps = world.texture(region, 3.0 / size, channel=channel + 3, gain=0.6)
    top = min(ys) - pad[1]
    light = 1.15 - 0.45 * np.clip((region.y - top) / (2 * pad[1] + max(ys) - min(ys)), 0, 1)
    shade = (0.8 + 0.35 * clumps + 0.15 * edge) * light
    c = np.clip(np.asarray(color)[None, None] * shade[..., None], 0, 1)
    world.canvas.paint(region, mask, world.look.haze(c, item.z), class_id, anomaly)


def paint_tree(world: World, item: Item) -> None:
    rng = np.random.default_rng(item.seed)
    z, s = item.z, 1.0 / item.z
    x, yb = world.screen(item.lateral, z)
    crown_bottom = rng.uniform(1.0, 4.5)
    crown_r = rng.uniform(1.2, 3.5)
    conifer = rng.random() < (0.3 if z > 8 else 0.0)
    top = crown_bottom + crown_r * (2.5 if conifer else 1.0)
    half = rng.uniform(0.1, 0.3) * s
    lean = rng.normal(0, 0.05)
    region = world.canvas.region(x - half - abs(lean) * top * s, yb - top * s, x + half + abs(lean) * top * s, yb)
    if not region.empty:
        up = np.clip((yb - region.y) / (top * s), 0, 1)  # 0 at the foot, 1 at the top
        centre = x + lean * (yb - region.y)
        mask = np.abs(region.x - centre) <= half * (1.0 - 0.5 * up) + 0.3 / world.canvas.scale
        mask &= region.y <= yb
        bark = jitter(rng, WOOD[rng.integers(len(WOOD))], 0.1) * 0.7
        streaks = world.texture(region, 8.0 / max(half, 1e-3) * 0.05, channel=5, stretch=(1.0, 0.15))
        side = np.clip((region.x - centre) / max(half, 1e-6), -1, 1)
        color = bark[None, None] * (0.85 + 0.2 * streaks - 0.15 * side)[..., None]
        world.canvas.paint(region, mask, world.look.haze(color, z), RUGD_ID["tree"])
    color = foliage(world, rng)
    cx, cy = x + lean * top * s * 0.5, yb - (crown_bottom + crown_r) * s
    if conifer:
        paint_conifer(world, item, rng, cx, yb - top * s, yb - crown_bottom * s, crown_r * s, color)
        return
    n = int(rng.integers(3, 7))
    centres = [(cx + rng.normal(0, 0.5) * crown_r * s, cy + rng.normal(0, 0.3) * crown_r * s) for _ in range(n)]
    radii = [(crown_r * s * rng.uniform(0.5, 0.85), crown_r * s * rng.uniform(0.45, 0.75)) for _ in range(n)]
    paint_blobs(world, item, rng, centres, radii, color, RUGD_ID["tree"], ragged=0.45)


def paint_conifer(world, item, rng, cx, top, bottom, half_base, color) -> None:
    region = world.canvas.region(cx - half_base * 1.4, top, cx + half_base * 1.4, bottom)
    if region.empty:
        return
    t = np.clip((region.y - top) / max(bottom - top, 1e-6), 0, 1)
    tiers = 0.75 + 0.25 * np.abs(np.sin(t * rng.uniform(14, 22)))  # layered branches
    edge = world.texture(region, 4.0 / half_base, channel=6, gain=0.6)
    mask = np.abs(region.x - cx) <= half_base * t * tiers * (1 + 0.3 * edge)
    shade = (0.75 + 0.3 * world.texture(region, 2.0 / half_base, channel=2)) * (1.1 - 0.3 * t)
    c = np.clip(color * 0.8 * shade[..., None], 0, 1)
    world.canvas.paint(region, mask, world.look.haze(c, item.z), RUGD_ID["tree"])


def paint_bush(world: World, item: Item) -> None:
    rng = np.random.default_rng(item.seed)
    z, s = item.z, 1.0 / item.z
    x, yb = world.screen(item.lateral, z)
    size = item.params.get("size", rng.uniform(0.3, 1.0))
    n = int(rng.integers(2, 5))
    centres, radii = [], []
    for _ in range(n):
        r = size * rng.uniform(0.5, 0.9)
        centres.append((x + rng.normal(0, 0.6) * size * s, yb - r * 0.7 * s))
        radii.append((r * s * rng.uniform(0.9, 1.3), r * s))
    class_id = RUGD_ID["grass"] if item.params.get("grassy") else RUGD_ID["bush"]
    color = foliage(world, rng) if class_id == RUGD_ID["bush"] else jitter(rng, world.look.grass(), 0.1)
    paint_blobs(world, item, rng, centres, radii, color, class_id, ragged=0.5, ground=yb + 0.2 * size * s)


def paint_rock(world: World, item: Item) -> None:
    rng = np.random.default_rng(item.seed)
    z, s = item.z, 1.0 / item.z
    x, yb = world.screen(item.lateral, z)
    rx = rng.uniform(0.1, 0.6) * rng.uniform(0.5, 1.0) * s
    ry = rx * rng.uniform(0.45, 0.8)
    region = world.canvas.region(x - rx * 1.3, yb - ry * 1.3, x + rx * 1.3, yb + ry * 0.2)
    if region.empty:
        return
    edge = world.texture(region, 3.0 / rx, channel=3)
    mask = shapes.ellipse(region, x, yb, rx, ry, 0.25 * edge) & (region.y <= yb + ry * 0.15)
    grey = jitter(rng, [(0.45, 0.44, 0.42), (0.5, 0.46, 0.4), (0.36, 0.36, 0.35)][rng.integers(3)], 0.1)
    light = 1.15 - 0.5 * np.clip((region.y - (yb - ry)) / (ry * 1.2), 0, 1)
    grain = world.texture(region, 5.0 / rx, channel=4)
    color = grey[None, None] * (light * (0.9 + 0.2 * grain))[..., None]
    world.canvas.paint(region, mask, world.look.haze(np.clip(color, 0, 1), z), RUGD_ID["rock"])


def paint_log(world: World, item: Item) -> None:
    rng = np.random.default_rng(item.seed)
    length, radius = rng.uniform(1.5, 4.0), rng.uniform(0.1, 0.25)
    angle = rng.uniform(-0.6, 0.6) + (np.pi / 2 if rng.random() < 0.3 else 0.0)
    dl, dz = np.cos(angle) * length / 2, np.sin(angle) * length / 2
    z0, z1 = max(item.z - dz, 0.8), max(item.z + dz, 0.8)
    p = world.screen(item.lateral - dl, z0, radius)
    q = world.screen(item.lateral + dl, z1, radius)
    r = stroke(world, 2 * radius, item.z)
    region = world.canvas.region(min(p[0], q[0]) - r, min(p[1], q[1]) - r, max(p[0], q[0]) + r, max(p[1], q[1]) + r)
    if region.empty:
        return
    mask = shapes.segment(region, p, q, r)
    bark = jitter(rng, WOOD[rng.integers(len(WOOD))], 0.12) * 0.8
    grain = world.texture(region, 2.0 / r, channel=7)
    color = bark[None, None] * (0.85 + 0.25 * grain)[..., None]
    world.canvas.paint(region, mask, world.look.haze(np.clip(color, 0, 1), item.z), RUGD_ID["log"])


def paint_fence(world: World, item: Item) -> None:
    """One fence bay: a post at the item and rails to the next post ``params['next']``."""
    rng = np.random.default_rng(item.seed)
    height = item.params.get("height", 1.1)
    wood = np.asarray(item.params.get("color", WOOD[0]), np.float32)
    next_lateral, next_z = item.params["next"]
    foot = world.screen(item.lateral, item.z)
    head = world.screen(item.lateral, item.z, height)
    r = stroke(world, 0.12, item.z)
    rails = [(world.screen(item.lateral, item.z, h), world.screen(next_lateral, next_z, h))
             for h in (height * 0.45, height * 0.9)]
    points = [foot, head] + [p for rail in rails for p in rail]
    region = world.canvas.region(*shapes.bbox_of(points, r))
    if region.empty:
        return
    mask = shapes.segment(region, foot, head, r)
    for p, q in rails:
        mask |= shapes.segment(region, p, q, stroke(world, 0.08, item.z))
    grain = world.texture(region, 2.0 / max(r, 1e-3), channel=1)
    color = wood[None, None] * (0.85 + 0.2 * grain)[..., None] * rng.uniform(0.9, 1.1)
    world.canvas.paint(region, mask, world.look.haze(np.clip(color, 0, 1), item.z), RUGD_ID["fence"])


def paint_pole(world: World, item: Item) -> None:
    rng = np.random.default_rng(item.seed)
    tall = rng.random() < 0.5
    height = rng.uniform(5, 9) if tall else rng.uniform(0.8, 1.6)
    width = rng.uniform(0.2, 0.3) if tall else rng.uniform(0.08, 0.15)
    foot, head = world.screen(item.lateral, item.z), world.screen(item.lateral, item.z, height)
    r = stroke(world, width, item.z)
    region = world.canvas.region(foot[0] - r, head[1], foot[0] + r, foot[1])
    if region.empty:
        return
    mask = shapes.rectangle(region, foot[0] - r, head[1], foot[0] + r, foot[1])
    base = [(0.35, 0.28, 0.2), (0.55, 0.55, 0.55), (0.3, 0.3, 0.3)][rng.integers(3)]
    grain = world.texture(region, 1.0 / max(r, 1e-3), channel=2, stretch=(1.0, 0.2))
    color = jitter(rng, base, 0.1)[None, None] * (0.9 + 0.15 * grain)[..., None]
    world.canvas.paint(region, mask, world.look.haze(np.clip(color, 0, 1), item.z), RUGD_ID["pole"])


def paint_sign(world: World, item: Item) -> None:
    rng = np.random.default_rng(item.seed)
    board_w, board_h = rng.uniform(0.4, 1.0), rng.uniform(0.3, 0.7)
    bottom = rng.uniform(0.9, 1.6)
    s = 1.0 / item.z
    foot = world.screen(item.lateral, item.z)
    top = world.screen(item.lateral, item.z, bottom + board_h)
    r = stroke(world, 0.1, item.z)
    post = world.canvas.region(foot[0] - r, top[1], foot[0] + r, foot[1])
    if not post.empty:
        mask = shapes.rectangle(post, foot[0] - r, top[1], foot[0] + r, foot[1])
        world.canvas.paint(post, mask, world.look.haze(jitter(rng, WOOD[1], 0.1), item.z), RUGD_ID["pole"])
    x0, x1 = foot[0] - board_w * s / 2, foot[0] + board_w * s / 2
    y0, y1 = top[1], top[1] + board_h * s
    board = world.canvas.region(x0, y0, x1, y1)
    if board.empty:
        return
    mask = shapes.rectangle(board, x0, y0, x1, y1)
    base = [(0.4, 0.28, 0.17), (0.15, 0.35, 0.2), (0.8, 0.7, 0.15), (0.85, 0.85, 0.82), (0.6, 0.15, 0.1)]
    face = jitter(rng, base[rng.integers(len(base))], 0.08)
    ink = np.where(face.mean() > 0.5, 0.15, 0.85).astype(np.float32)
    lines = (np.abs(((board.y - y0) / max(y1 - y0, 1e-6)) * 4 % 1 - 0.5) < 0.12) & (
        np.abs(board.x - foot[0]) < board_w * s * 0.35)
    lines &= world.texture(board, 8.0 / max(board_w * s, 1e-3), channel=3) > -0.2
    color = np.where(lines[..., None], ink, face[None, None])
    world.canvas.paint(board, mask, world.look.haze(color, item.z), RUGD_ID["sign"])


def paint_tuft(world: World, item: Item) -> None:
    """A clump of tall grass blades (an occluder in front of things)."""
    rng = np.random.default_rng(item.seed)
    height = item.params.get("height", rng.uniform(0.2, 0.6))
    spread = item.params.get("spread", rng.uniform(0.3, 1.0))
    foot = world.screen(item.lateral, item.z)
    n = int(rng.integers(10, 30))
    r = stroke(world, 0.015, item.z)
    blades = []
    for _ in range(n):
        base_x = foot[0] + rng.uniform(-0.5, 0.5) * spread / item.z
        tip = (base_x + rng.normal(0, 0.25) * height / item.z, foot[1] - rng.uniform(0.5, 1.0) * height / item.z)
        blades.append(((base_x, foot[1]), tip))
    region = world.canvas.region(*shapes.bbox_of([p for b in blades for p in b], r))
    if region.empty:
        return
    mask = np.zeros((region.y.shape[0], region.x.shape[1]), bool)
    for p, q in blades:
        mask |= shapes.segment(region, p, q, r)
    base = jitter(rng, world.look.grass(), 0.12)
    light = 0.75 + 0.4 * np.clip((foot[1] - region.y) / max(height / item.z, 1e-6), 0, 1)
    color = base[None, None] * light[..., None]
    world.canvas.paint(region, mask, world.look.haze(np.clip(color, 0, 1), item.z), RUGD_ID["grass"])


PAINTERS = {
    "tree": paint_tree, "bush": paint_bush, "rock": paint_rock, "log": paint_log,
    "fence": paint_fence, "pole": paint_pole, "sign": paint_sign, "tuft": paint_tuft,
}
