"""Painters of the novel anomaly kinds: object kinds, colours, textures and shapes the world never draws.

Each painter takes the world and an :class:`Item` whose ``params`` hold ``extent`` (the object's
largest size, metres) and draws from ``item.seed`` only. It returns a description for the
manifest: ``style``, ``look`` (``saturated``, ``camouflage`` or ``neutral``), ``texture`` and
``colours``. ``KINDS`` maps kind -> (painter, (min, max) extent in metres).
"""

from __future__ import annotations

import numpy as np

from anomsynth.world import canvas as shapes
from anomsynth.world.layout import World
from anomsynth.world.novel_camouflage import (
    paint_checker_mat,
    paint_foam,
    paint_smoke,
    paint_star,
    paint_stone_cube,
)
from anomsynth.world.novel_parts import (
    BLACK,
    SATURATED,
    cells,
    choose,
    described,
    highlight,
    lambert,
    mix,
    saturated,
    scene_colours,
    stripes,
)
from anomsynth.world.object_frame import ObjectFrame
from anomsynth.world.objects import Item
from anomsynth.world.palette import jitter


def paint_ball(world: World, item: Item) -> dict:
    """A shaded sphere on the ground: one saturated colour or beach-ball segments."""
    rng = np.random.default_rng(item.seed)
    b = ObjectFrame(world, item)
    r = item.params["extent"] / 2
    region = b.box(-r, 0, r, 2 * r)
    u, v = b.uv(region)
    dx, dy = u / r, (v - r) / r
    d2 = dx**2 + dy**2
    nz = np.sqrt(np.clip(1 - d2, 0, 1))
    if rng.random() < 0.5:
        name, base = saturated(rng)
        colour, names, style = base[None, None] * np.ones_like(d2)[..., None], [name], "solid"
    else:
        picks = [saturated(rng) for _ in range(int(rng.integers(2, 4)))]
        names = [n for n, _ in picks] + ["white"]
        palette = np.stack([c for _, c in picks] + [np.asarray(SATURATED["white"], np.float32)])
        longitude = np.arctan2(dx, np.maximum(nz, 1e-6)) + rng.uniform(0, np.pi)
        sector = np.floor(longitude / (np.pi / 3)).astype(np.int64) % len(palette)
        colour, style = palette[sector], "segments"
    colour = colour * lambert(dx, dy, nz)[..., None] + 0.6 * highlight(dx, dy, nz)[..., None]
    b.paint(region, d2 <= 1, colour)
    return described(style, "saturated", "smooth shading", names)


def paint_tyre(world: World, item: Item) -> dict:
    """A lone tyre, upright (the background shows through its hole) or lying flat."""
    rng = np.random.default_rng(item.seed)
    b = ObjectFrame(world, item)
    outer = item.params["extent"] / 2
    inner = outer * rng.uniform(0.48, 0.6)
    rubber = jitter(rng, (0.07, 0.07, 0.08), 0.1)
    if rng.random() < 0.6:
        region = b.box(-outer, 0, outer, 2 * outer)
        u, v = b.uv(region)
        d = np.sqrt(u**2 + (v - outer) ** 2)
        angle = np.arctan2(v - outer, u)
        tread = (d > outer * 0.85) & stripes(angle, 2 * np.pi / int(rng.integers(18, 30)))
        colour = choose(tread, rubber * 0.45, rubber * (1.0 + 0.8 * (d < inner * 1.15)[..., None]))
        b.paint(region, (d <= outer) & (d >= inner), colour)
        return described("upright", "neutral", "tread stripes", ["black"])
    squash, width = rng.uniform(0.25, 0.4), outer * rng.uniform(0.35, 0.55)
    region = b.box(-outer, 0, outer, width + 2 * outer * squash)
    u, v = b.uv(region)
    top = width + outer * squash  # centre of the top ellipse
    on_top = (u / outer) ** 2 + ((v - top) / (outer * squash)) ** 2 <= 1
    hole = (u / inner) ** 2 + ((v - top) / (inner * squash)) ** 2 <= 1
    on_bottom = (u / outer) ** 2 + ((v - outer * squash) / (outer * squash)) ** 2 <= 1
    side = (np.abs(u) <= outer) & (v >= 0) & (v <= top) | on_bottom
    tread = side & ~on_top & stripes(u + v, outer / 5)
    colour = choose(tread, rubber * 0.5, rubber * (1.0 + 0.6 * on_top[..., None]))
    b.paint(region, (on_top & ~hole) | (side & ~on_top), colour)
    return described("lying", "neutral", "tread stripes", ["black"])


def paint_pipe(world: World, item: Item) -> dict:
    """A straight pipe lying on the ground at an angle: cylinder shading, saturated or metal."""
    rng = np.random.default_rng(item.seed)
    length = item.params["extent"]
    radius = max(length * rng.uniform(0.04, 0.09), 0.05)
    angle = rng.uniform(-0.7, 0.7) + (np.pi / 2 if rng.random() < 0.3 else 0.0)
    dl, dz = np.cos(angle) * length / 2, np.sin(angle) * length / 2
    p = world.screen(item.lateral - dl, max(item.z - dz, 0.8), radius)
    q = world.screen(item.lateral + dl, max(item.z + dz, 0.8), radius)
    r = max(radius / item.z, 0.5 / world.canvas.scale)
    region = world.canvas.region(*shapes.bbox_of([p, q], r))
    if region.empty:
        return described("lying", "saturated", "cylinder shading", [])
    axis = np.array([q[0] - p[0], q[1] - p[1]])
    normal = np.array([-axis[1], axis[0]]) / max(np.linalg.norm(axis), 1e-9)
    across = np.clip(((region.x - p[0]) * normal[0] + (region.y - p[1]) * normal[1]) / r, -1, 1)
    if rng.random() < 0.7:
        name, base = saturated(rng, exclude=("purple",))
        look, names = "saturated", [name]
    else:
        base, look, names = jitter(rng, (0.7, 0.72, 0.75), 0.05), "neutral", ["metal"]
    shade = 0.45 + 0.55 * np.sqrt(1 - across**2) + 0.5 * np.exp(-((across + 0.45) / 0.15) ** 2)
    b = ObjectFrame(world, item)
    b.paint(region, shapes.segment(region, p, q, r), base[None, None] * shade[..., None])
    return described("lying", look, "cylinder shading", names)


def paint_fallen_sign(world: World, item: Item) -> dict:
    """A tilted panel resting on the ground: hazard stripes or rows of text-like dashes."""
    rng = np.random.default_rng(item.seed)
    b = ObjectFrame(world, item)
    w = item.params["extent"]
    h = w * rng.uniform(0.45, 0.7)
    tilt = rng.uniform(-0.6, 0.6)
    reach = np.hypot(w / 2, h)
    region = b.box(-reach, -0.05 * h, reach, reach)
    u, v = b.uv(region)
    pu, pv = np.cos(tilt) * u + np.sin(tilt) * v, -np.sin(tilt) * u + np.cos(tilt) * v
    mask = (np.abs(pu) <= w / 2) & (pv >= 0) & (pv <= h) & (v >= -0.04 * h)
    border = (np.abs(pu) > w / 2 * 0.92) | (pv < h * 0.08) | (pv > h * 0.92)
    if rng.random() < 0.5:
        pair = [("yellow", "black"), ("red", "white"), ("orange", "white"), ("magenta", "white")][rng.integers(4)]
        colours = [SATURATED[n] if n != "black" else BLACK for n in pair]
        face = choose(stripes(pu + pv * rng.choice([-1, 1]), w / rng.uniform(5, 9)), *colours)
        style, texture = "hazard", "diagonal stripes"
    else:
        pair = (["white", "yellow", "cyan", "orange"][rng.integers(4)], "black")
        n_rows = int(rng.integers(3, 6))
        row = np.floor((pv - 0.15 * h) / (0.7 * h / n_rows))
        in_row = np.mod((pv - 0.15 * h) / (0.7 * h / n_rows), 1.0) < 0.55
        words = cells(rng, pu + w, row * (w / 12) + 1e-6, w / 12, 4) > 0
        ink = in_row & words & (row >= 0) & (row < n_rows) & (np.abs(pu) < w * 0.4)
        face = choose(ink, BLACK, SATURATED[pair[0]])
        style, texture = "text", "text-like stripes"
    b.paint(region, mask, choose(border, BLACK, face))
    return described(style, "saturated", texture, pair)


def paint_printed_box(world: World, item: Item) -> dict:
    """A box with a printed front face: a block code, colour bands or a logo disk."""
    rng = np.random.default_rng(item.seed)
    b = ObjectFrame(world, item, mirror=item.lateral > 0)
    w = item.params["extent"] * rng.uniform(0.7, 1.0)
    h = item.params["extent"] * rng.uniform(0.55, 1.0)
    depth = w * rng.uniform(0.5, 1.0)
    name, base = saturated(rng)
    other_name, other = saturated(rng, exclude=(name,))
    b.polygon([b.p(w / 2, 0), b.back(w / 2, 0, depth), b.back(w / 2, h, depth), b.p(w / 2, h)], base * 0.6)
    if world.cam_height > h:
        b.polygon([b.p(-w / 2, h), b.p(w / 2, h), b.back(w / 2, h, depth), b.back(-w / 2, h, depth)], base * 1.2)
    region = b.box(-w / 2, 0, w / 2, h)
    u, v = b.uv(region)
    mask = (np.abs(u) <= w / 2) & (v >= 0) & (v <= h)
    style = ("code", "bands", "logo")[rng.integers(3)]
    if style == "code":
        n = int(rng.integers(5, 9))
        code = cells(rng, u + w / 2, v, w / n, 2) > 0
        inside = (np.abs(u) < w * 0.4) & (v > h * 0.1) & (v < h * 0.9)
        face, texture = choose(code & inside, BLACK, base), "block code"
    elif style == "bands":
        face, texture = choose(stripes(v, h / rng.uniform(3, 7)), other, base), "colour bands"
    else:
        disk = u**2 + (v - h * 0.6) ** 2 <= (min(w, h) * 0.28) ** 2
        line = (np.abs(u) < w * 0.35) & (np.abs(v - h * 0.18) < h * 0.05)
        face, texture = choose(disk | line, other, base), "logo"
    b.paint(region, mask, face)
    return described(style, "saturated", texture, [name, other_name])


def paint_litter(world: World, item: Item) -> dict:
    """Small scattered pieces (cans, paper, bottles) in saturated colours, white and silver."""
    rng = np.random.default_rng(item.seed)
    e = item.params["extent"]
    n = int(rng.integers(5, 12))
    pieces = [(item.lateral + rng.normal(0, e / 3), max(item.z + rng.normal(0, e / 4), 0.8)) for _ in range(n)]
    names = []
    for lateral, z in sorted(pieces, key=lambda p: -p[1]):
        piece = Item(item.kind, lateral, z, item.seed, item.anomaly)
        b = ObjectFrame(world, piece)
        kind = ("can", "paper", "bottle")[rng.integers(3)]
        w, h = {"can": (0.1, 0.18), "paper": (0.3, 0.1), "bottle": (0.1, 0.3)}[kind]
        w, h = max(w, 2 * b.min_radius()), max(h, 2 * b.min_radius())
        name, colour = ("white", np.asarray(SATURATED["white"])) if kind == "paper" else saturated(rng)
        names.append(name)
        region = b.box(-w / 2, 0, w / 2, h)
        u, v = b.uv(region)
        b.paint(region, (np.abs(u) <= w / 2) & (v >= 0) & (v <= h), colour)
    return described("pieces", "saturated", "flat", sorted(set(names)))


def paint_banner(world: World, item: Item) -> dict:
    """A panel on two legs: a smooth colour gradient, fine hatching or a pixel camouflage."""
    rng = np.random.default_rng(item.seed)
    b = ObjectFrame(world, item)
    w = item.params["extent"]
    h, clearance = w * rng.uniform(0.35, 0.6), w * rng.uniform(0.15, 0.4)
    leg = max(0.03, b.min_radius())
    region = b.box(-w / 2, 0, w / 2, clearance + h)
    u, v = b.uv(region)
    legs = (np.abs(np.abs(u) - w * 0.4) <= leg) & (v >= 0) & (v <= clearance)
    b.paint(region, legs, np.asarray((0.3, 0.3, 0.32)))
    panel = (np.abs(u) <= w / 2) & (v >= clearance) & (v <= clearance + h)
    style = ("gradient", "hatch", "pixel-camouflage")[rng.integers(3)]
    if style == "gradient":
        n1, c1 = saturated(rng)
        n2, c2 = saturated(rng, exclude=(n1,))
        t = np.clip((u / w + 0.5) * np.cos(rng.uniform(0, 1)) + (v - clearance) / h * 0.3, 0, 1)
        face, look, texture, names = mix(c1, c2, t), "saturated", "smooth gradient", [n1, n2]
    elif style == "hatch":
        n1, c1 = saturated(rng)
        n2, c2 = saturated(rng, exclude=(n1,))
        face = choose(stripes(u + v, w / rng.uniform(14, 28)), c1, c2 * 0.4)
        look, texture, names = "saturated", "high-frequency stripes", [n1, n2]
    else:
        palette = np.stack(scene_colours(world, rng))
        face = palette[cells(rng, u + w, v, w / rng.uniform(10, 20), len(palette))]
        look, texture, names = "camouflage", "high-frequency cells", ["scene colours"]
    b.paint(region, panel, face)
    return described(style, look, texture, names)


def paint_barrier(world: World, item: Item) -> dict:
    """A road barrier: striped plank(s) on A-frame legs."""
    rng = np.random.default_rng(item.seed)
    b = ObjectFrame(world, item)
    w = item.params["extent"]
    top, plank = w * rng.uniform(0.4, 0.55), w * rng.uniform(0.08, 0.13)
    pair = [("red", "white"), ("yellow", "black"), ("orange", "white")][rng.integers(3)]
    colours = [SATURATED[n] if n != "black" else BLACK for n in pair]
    region = b.box(-w / 2, 0, w / 2, top)
    u, v = b.uv(region)
    leg = max(0.025, b.min_radius())
    legs = np.zeros(np.broadcast(u, v).shape, bool)
    for centre in (-w * 0.38, w * 0.38):
        for lean in (-0.2, 0.2):
            legs |= np.abs(u - centre - lean * (top - v) * 0.5) <= leg
    b.paint(region, legs & (v >= 0), np.asarray((0.85, 0.85, 0.85)))
    planks = np.abs(v - (top - plank / 2)) <= plank / 2
    if rng.random() < 0.4:
        planks |= np.abs(v - (top - plank * 2.2)) <= plank / 2
    face = choose(stripes(u - v, w / rng.uniform(6, 10)), *colours)
    b.paint(region, planks & (np.abs(u) <= w / 2), face)
    return described("barrier", "saturated", "diagonal stripes", pair)


def paint_tent(world: World, item: Item) -> dict:
    """A dome tent: saturated shaded fabric, seams that meet at the top, a dark door."""
    rng = np.random.default_rng(item.seed)
    b = ObjectFrame(world, item, mirror=rng.random() < 0.5)
    w = item.params["extent"]
    h = w * rng.uniform(0.45, 0.65)
    region = b.box(-w / 2, 0, w / 2, h)
    u, v = b.uv(region)
    du, dv = u / (w / 2), v / h
    dome = (du**2 + dv**2 <= 1) & (v >= 0)
    nz = np.sqrt(np.clip(1 - du**2 - dv**2, 0, 1))
    name, fabric = saturated(rng, exclude=("white",))
    trim_name, trim = saturated(rng, exclude=(name,))
    meridian = du / np.maximum(np.sqrt(np.clip(1 - dv**2, 1e-6, 1)), 1e-3)
    seams = np.abs(np.mod(meridian * 2.5 + 0.5, 1.0) - 0.5) < 0.04
    colour = choose(dv < 0.22, trim, fabric) * lambert(du, dv, nz)[..., None]
    colour = choose(seams, colour * 0.5, colour)
    door_u = rng.uniform(-0.3, 0.3)
    door = ((du - door_u) / 0.25) ** 2 + (dv / 0.6) ** 2 <= 1
    b.paint(region, dome, choose(door, np.asarray((0.08, 0.08, 0.1)), colour))
    return described("dome", "saturated", "seams, shading", [name, trim_name])


KINDS = {  # kind -> (painter, (min, max) extent in metres)
    "ball": (paint_ball, (0.25, 1.0)),
    "tyre": (paint_tyre, (0.55, 1.0)),
    "pipe": (paint_pipe, (1.2, 4.0)),
    "fallen-sign": (paint_fallen_sign, (0.5, 1.2)),
    "printed-box": (paint_printed_box, (0.3, 1.2)),
    "checker-mat": (paint_checker_mat, (1.0, 3.0)),
    "stone-cube": (paint_stone_cube, (0.3, 1.4)),
    "foam": (paint_foam, (0.4, 1.5)),
    "smoke": (paint_smoke, (1.0, 3.0)),
    "litter": (paint_litter, (0.6, 1.5)),
    "banner": (paint_banner, (0.8, 2.5)),
    "barrier": (paint_barrier, (1.0, 2.0)),
    "tent": (paint_tent, (1.5, 3.0)),
    "star": (paint_star, (0.4, 1.5)),
}
