"""Out-of-distribution objects from RUGD's OOD classes, drawn as structured shapes.

Every part of an anomaly is painted with its OOD class and its anomaly index, hard-edged, on the
anomalous layer only (the clean twin never sees it). Parts are described in metres in the
object's own frame: ``u`` to the right along the image plane, ``v`` up from the ground.
"""

from __future__ import annotations

import numpy as np

from anomsynth.world import canvas as shapes
from anomsynth.world.layout import World
from anomsynth.world.object_frame import ObjectFrame
from anomsynth.world.objects import Item
from anomsynth.world.palette import ARTIFICIAL, WOOD, jitter

SKIN = [(0.86, 0.66, 0.52), (0.62, 0.44, 0.32), (0.4, 0.27, 0.2), (0.92, 0.76, 0.64)]
GLASS = (0.12, 0.14, 0.17)


def pick(rng: np.random.Generator, colors) -> np.ndarray:
    return jitter(rng, colors[rng.integers(len(colors))], 0.08)


def paint_vehicle(world: World, item: Item) -> None:
    rng = np.random.default_rng(item.seed)
    f = ObjectFrame(world, item, mirror=rng.random() < 0.5)
    paint = pick(rng, ARTIFICIAL)
    dark = paint * 0.55
    tyre, hub = np.array([0.07, 0.07, 0.08]), pick(rng, [(0.55, 0.55, 0.55), (0.3, 0.3, 0.3)])
    style = ("car", "suv", "pickup", "van", "front", "atv")[rng.choice(6, p=[0.22, 0.2, 0.2, 0.13, 0.15, 0.1])]
    if style == "front":  # seen from the front or back, e.g. parked on the trail
        w = rng.uniform(1.7, 2.0)
        top = rng.uniform(1.4, 1.9)
        for side in (-1, 1):
            f.rect(side * w * 0.5 - 0.1, 0.0, side * w * 0.5 - side * 0.35 - 0.1 * side, 0.55, tyre, 0.0)
        f.poly([(-w / 2, 0.3), (w / 2, 0.3), (w / 2, 0.95), (w * 0.42, 1.0), (-w * 0.42, 1.0), (-w / 2, 0.95)], paint)
        f.poly([(-w * 0.42, 1.0), (w * 0.42, 1.0), (w * 0.36, top), (-w * 0.36, top)], paint * 0.9)
        f.poly([(-w * 0.38, 1.04), (w * 0.38, 1.04), (w * 0.33, top - 0.08), (-w * 0.33, top - 0.08)], GLASS, 0.15)
        f.rect(-w * 0.25, 0.45, w * 0.25, 0.7, dark, 0.1)
        for side in (-1, 1):
            f.rect(side * w * 0.32, 0.72, side * w * 0.45, 0.82, (0.9, 0.88, 0.75), 0.0)
        return
    if style == "atv":
        length = rng.uniform(1.8, 2.2)
        for u in (-0.32, 0.32):
            f.disk(u * length, 0.3, 0.3, tyre)
            f.disk(u * length, 0.3, 0.13, hub)
        f.poly([(-0.5 * length, 0.5), (0.5 * length, 0.5), (0.45 * length, 0.75), (-0.45 * length, 0.75)], paint)
        f.rect(-0.2 * length, 0.75, 0.05 * length, 0.85, (0.1, 0.1, 0.1), 0.0)
        f.line((0.25 * length, 0.75), (0.3 * length, 1.05), 0.05, dark)
        f.line((0.22 * length, 1.05), (0.38 * length, 1.05), 0.05, dark)
        return
    length = {"car": 4.3, "suv": 4.6, "pickup": 5.2, "van": 4.9}[style] * rng.uniform(0.9, 1.1)
    roof = {"car": 1.42, "suv": 1.75, "pickup": 1.8, "van": 2.0}[style] * rng.uniform(0.95, 1.05)
    belt = roof * 0.58
    l2 = length / 2
    f.poly([(-l2, 0.32), (l2, 0.32), (l2, belt - 0.12), (l2 - 0.12, belt), (-l2 + 0.1, belt), (-l2, belt - 0.1)], paint)
    if style == "pickup":
        cabin = [(0.45 * l2, belt), (0.2 * l2, roof), (-0.25 * l2, roof), (-0.28 * l2, belt)]
        f.rect(-l2, belt, -0.3 * l2, belt + 0.12, dark)
    elif style == "van":
        cabin = [(0.8 * l2, belt), (0.55 * l2, roof), (-l2, roof), (-l2, belt)]
    else:
        rear = -0.95 * l2 if style == "suv" else -0.7 * l2
        cabin = [
            (0.55 * l2, belt),
            (0.2 * l2, roof),
            (rear + 0.1, roof),
            (rear - (0.05 if style == "suv" else 0.25), belt),
        ]
    f.poly(cabin, paint * 0.95)
    windows = [(u * 0.9 + (cabin[0][0] + cabin[3][0]) * 0.05, belt + (v - belt) * 0.85 + 0.04) for u, v in cabin]
    f.poly(windows, GLASS, 0.2)
    pillar = (cabin[1][0] + cabin[2][0]) / 2
    f.line((pillar, belt), (pillar, roof - 0.05), 0.08, paint * 0.95)
    f.line((-l2 + 0.2, belt - 0.25), (l2 - 0.2, belt - 0.25), 0.03, dark)
    f.rect(l2 - 0.12, belt - 0.3, l2, belt - 0.15, (0.9, 0.85, 0.7), 0.0)
    f.rect(-l2, belt - 0.3, -l2 + 0.08, belt - 0.15, (0.6, 0.08, 0.06), 0.0)
    for u in (-0.64 * l2, 0.66 * l2):
        f.disk(u, 0.36, 0.42, dark * 0.5)
        f.disk(u, 0.36, 0.36, tyre)
        f.disk(u, 0.36, 0.18, hub)


def paint_building(world: World, item: Item) -> None:
    rng = np.random.default_rng(item.seed)
    f = ObjectFrame(world, item, mirror=item.lateral > 0)  # the side face that faces the camera
    small = rng.random() < 0.45
    width = rng.uniform(2.2, 4.0) if small else rng.uniform(5.0, 11.0)
    wall = rng.uniform(2.0, 2.6) if small else rng.uniform(2.6, 4.5)
    depth = width * rng.uniform(0.6, 1.2)
    pitch = rng.uniform(0.25, 0.6) * width
    walls = pick(rng, ARTIFICIAL[:6] + WOOD + [(0.55, 0.15, 0.12), (0.7, 0.65, 0.55)])
    roof_color = pick(rng, [(0.25, 0.25, 0.27), (0.35, 0.22, 0.15), (0.45, 0.25, 0.15), (0.2, 0.3, 0.22)])
    w2 = width / 2
    side = [f.p(w2, 0), f.back(w2, 0, depth), f.back(w2, wall, depth), f.p(w2, wall)]
    f.fill(side, walls * 0.7)
    roof_side = [
        f.p(0, wall + pitch),
        f.back(0, wall + pitch, depth),
        f.back(w2 + 0.3, wall - 0.1, depth),
        f.p(w2 + 0.3, wall - 0.1),
    ]
    f.fill(roof_side, roof_color)
    f.rect(-w2, 0, w2, wall, walls, 0.08)
    f.poly([(-w2 - 0.3, wall - 0.1), (w2 + 0.3, wall - 0.1), (0, wall + pitch)], walls * 0.92)
    f.line((-w2 - 0.3, wall - 0.1), (0, wall + pitch), 0.2, roof_color)
    f.line((w2 + 0.3, wall - 0.1), (0, wall + pitch), 0.2, roof_color)
    for k in range(int(wall / 0.35)):  # siding boards
        v = 0.35 * (k + 1)
        f.line((-w2, v), (w2, v), 0.03, walls * 0.8)
    door_u = rng.uniform(-w2 + 0.6, w2 - 1.4) if width > 2.5 else -0.45
    f.rect(door_u, 0, door_u + 0.9, min(2.0, wall - 0.2), walls * 0.4 if rng.random() < 0.5 else pick(rng, WOOD) * 0.6)
    n_windows = int(rng.integers(0, 2 if small else 4))
    for k in range(n_windows):
        u = -w2 + (k + 0.5) * width / max(n_windows, 1) - 0.4
        if abs(u + 0.4 - (door_u + 0.45)) < 1.0:
            continue
        f.rect(u - 0.08, 0.95, u + 0.88, 1.95, (0.85, 0.85, 0.82), 0.0)
        f.rect(u, 1.03, u + 0.8, 1.87, GLASS, 0.2)


def paint_person(world: World, item: Item) -> None:
    rng = np.random.default_rng(item.seed)
    f = ObjectFrame(world, item, mirror=rng.random() < 0.5)
    k = rng.uniform(0.85, 1.1)  # body scale; 1 = 1.75 m
    skin, shirt = pick(rng, SKIN), pick(rng, ARTIFICIAL + [(0.85, 0.5, 0.1), (0.7, 0.1, 0.1), (0.2, 0.35, 0.7)])
    pants = pick(rng, [(0.15, 0.18, 0.3), (0.1, 0.1, 0.1), (0.45, 0.4, 0.3), (0.25, 0.3, 0.2), (0.35, 0.35, 0.35)])
    stride, swing = rng.uniform(0, 0.25), rng.uniform(-0.3, 0.3)
    hip, shoulder = 0.92 * k, 1.45 * k
    for side in (-1, 1):
        f.line((side * 0.09 * k, hip), (side * (0.1 * k) + side * stride * k, 0.06), 0.16 * k, pants)
        f.line(
            (side * stride * k + side * 0.1 * k, 0.06),
            (side * stride * k + side * 0.1 * k + 0.12, 0.02),
            0.1,
            (0.12, 0.1, 0.08),
        )
    if rng.random() < 0.35:  # backpack
        f.rect(-0.26 * k, 1.0 * k, 0.26 * k, 1.4 * k, pick(rng, ARTIFICIAL))
    f.poly([(-0.17 * k, hip), (0.17 * k, hip), (0.22 * k, shoulder), (-0.22 * k, shoulder)], shirt, 0.1)
    for side in (-1, 1):
        hand = (side * 0.27 * k + side * max(0, swing * side) * 0.5, 0.88 * k + abs(swing) * 0.2)
        f.line((side * 0.2 * k, shoulder - 0.04), hand, 0.11 * k, shirt * 0.9)
        f.disk(hand[0], hand[1], 0.05 * k, skin)
    f.disk(0, 1.62 * k, 0.115 * k, skin, squash=1.15)
    if rng.random() < 0.5:  # hair or a cap
        f.fill(
            [f.p(-0.13 * k, 1.66 * k), f.p(0.13 * k, 1.78 * k)],
            pick(rng, [(0.1, 0.08, 0.06), (0.3, 0.2, 0.1), (0.3, 0.35, 0.2)]),
            0.0,
            lambda r: (
                shapes.ellipse(r, *f.p(0, 1.66 * k), 0.12 * k * f.s, 0.1 * k * f.s) & (r.y <= f.p(0, 1.67 * k)[1])
            ),
        )


def paint_container(world: World, item: Item) -> None:
    rng = np.random.default_rng(item.seed)
    f = ObjectFrame(world, item, mirror=item.lateral > 0)
    style = ("barrel", "crate", "bin", "cone", "cooler", "dumpster", "tarp")[rng.integers(7)]
    color = pick(rng, ARTIFICIAL + [(0.15, 0.3, 0.6), (0.2, 0.4, 0.25), (0.85, 0.75, 0.2)])
    if style == "barrel":
        w, h = 0.6, 0.9
        f.rect(-w / 2, 0, w / 2, h, color, 0.1)
        for v in (0.28, 0.62):
            f.rect(-w / 2, v, w / 2, v + 0.05, color * 0.6, 0.0)
        f.disk(0, h, w / 2, color * 1.2, squash=0.25)
    elif style == "crate":
        w = rng.uniform(0.7, 1.5)
        h = w * rng.uniform(0.6, 1.0)
        wood = pick(rng, WOOD)
        f.fill([f.p(w / 2, 0), f.back(w / 2, 0, w * 0.8), f.back(w / 2, h, w * 0.8), f.p(w / 2, h)], wood * 0.7)
        f.fill([f.p(-w / 2, h), f.p(w / 2, h), f.back(w / 2, h, w * 0.8), f.back(-w / 2, h, w * 0.8)], wood * 1.15)
        f.rect(-w / 2, 0, w / 2, h, wood, 0.1)
        for k in range(1, 4):
            f.line((-w / 2, h * k / 4), (w / 2, h * k / 4), 0.03, wood * 0.6)
        f.line((-w / 2, 0), (w / 2, h), 0.06, wood * 0.8)
    elif style == "bin":
        f.poly([(-0.28, 0), (0.28, 0), (0.33, 1.0), (-0.33, 1.0)], color, 0.1)
        f.rect(-0.36, 1.0, 0.36, 1.1, color * 0.7, 0.0)
    elif style == "cone":
        orange = jitter(rng, (0.9, 0.4, 0.08), 0.05)
        f.rect(-0.2, 0, 0.2, 0.04, orange * 0.8, 0.0)
        f.poly([(-0.15, 0.04), (0.15, 0.04), (0.03, 0.7), (-0.03, 0.7)], orange, 0.0)
        f.poly([(-0.1, 0.3), (0.1, 0.3), (0.08, 0.4), (-0.08, 0.4)], (0.9, 0.9, 0.9), 0.0)
    elif style == "cooler":
        f.rect(-0.35, 0, 0.35, 0.4, color, 0.05)
        f.rect(-0.37, 0.4, 0.37, 0.48, (0.9, 0.9, 0.88), 0.0)
    elif style == "dumpster":
        w, h = rng.uniform(1.8, 2.5), rng.uniform(1.1, 1.5)
        f.fill([f.p(w / 2, 0.1), f.back(w / 2, 0.1, 1.4), f.back(w / 2, h, 1.4), f.p(w / 2, h)], color * 0.7)
        f.poly([(-w / 2, 0.1), (w / 2, 0.1), (w / 2 + 0.1, h), (-w / 2 - 0.1, h)], color, 0.12)
        f.rect(-w / 2 - 0.15, h, w / 2 + 0.15, h + 0.1, color * 0.6, 0.0)
        for u in (-w / 3, w / 3):
            f.disk(u, 0.08, 0.08, (0.1, 0.1, 0.1))
    else:  # a tarp-covered heap
        w = rng.uniform(1.0, 2.5)
        f.poly([(-w / 2, 0), (w / 2, 0), (w * 0.4, w * 0.3), (w * 0.1, w * 0.42), (-w * 0.3, w * 0.35)], color, 0.2)


def paint_picnic_table(world: World, item: Item) -> None:
    rng = np.random.default_rng(item.seed)
    f = ObjectFrame(world, item, mirror=False)
    wood = pick(rng, WOOD + [(0.3, 0.35, 0.25), (0.45, 0.45, 0.42)])
    length = rng.uniform(1.6, 2.4)
    l2 = length / 2
    for u in (-0.33 * length, 0.33 * length):
        f.line((u - 0.35, 0.0), (u + 0.02, 0.74), 0.08, wood * 0.75)
        f.line((u + 0.35, 0.0), (u - 0.02, 0.74), 0.08, wood * 0.75)
        f.line((u - 0.45, 0.44), (u + 0.45, 0.44), 0.06, wood * 0.7)
    f.rect(-l2, 0.41, l2, 0.47, wood * 0.9)  # bench
    f.rect(-l2, 0.72, l2, 0.79, wood)  # top
    if rng.random() < 0.6:  # the near bench, half a metre closer: lower and larger on screen
        near = (
            f.world.screen(item.lateral - l2, item.z - 0.5, 0.47),
            f.world.screen(item.lateral + l2, item.z - 0.5, 0.41),
        )
        if item.z > 1.5:
            f.fill([near[0], (near[1][0], near[0][1]), near[1], (near[0][0], near[1][1])], wood * 0.95)


def paint_bicycle(world: World, item: Item) -> None:
    rng = np.random.default_rng(item.seed)
    f = ObjectFrame(world, item, mirror=rng.random() < 0.5)
    frame = pick(rng, ARTIFICIAL + [(0.7, 0.1, 0.1), (0.1, 0.3, 0.7)])
    tyre = np.array([0.08, 0.08, 0.08])
    rear, crank, seat, head, front = (-0.52, 0.34), (-0.05, 0.3), (-0.2, 0.86), (0.38, 0.82), (0.52, 0.34)
    for u, v in (rear, front):
        f.disk(u, v, 0.35, tyre, inner=0.3)
        f.disk(u, v, 0.04, (0.5, 0.5, 0.5))
    for a, b in ((rear, crank), (rear, seat), (seat, crank), (seat, head), (head, crank), (head, front)):
        f.line(a, b, 0.045, frame)
    f.line(head, (0.33, 1.0), 0.04, frame)
    f.line((0.26, 1.0), (0.4, 1.0), 0.04, (0.1, 0.1, 0.1))
    f.line((seat[0] - 0.1, 0.9), (seat[0] + 0.08, 0.9), 0.06, (0.1, 0.1, 0.1))


def paint_bridge(world: World, item: Item) -> None:
    rng = np.random.default_rng(item.seed)
    f = ObjectFrame(world, item, mirror=False)
    span = item.params.get("span", rng.uniform(8, 22))
    deck = rng.uniform(0.4, 1.6)
    steel = rng.random() < 0.35
    color = pick(rng, [(0.4, 0.4, 0.4), (0.2, 0.3, 0.22), (0.5, 0.3, 0.15)]) if steel else pick(rng, WOOD)
    s2 = span / 2
    f.rect(-s2, deck, s2, deck + 0.35, color, 0.1)
    f.line((-s2, deck + 1.1), (s2, deck + 1.1), 0.08, color * 0.85)
    f.line((-s2, deck + 0.65), (s2, deck + 0.65), 0.05, color * 0.85)
    posts = int(span / 1.6) + 1
    for k in range(posts):
        u = -s2 + k * span / max(posts - 1, 1)
        f.line((u, deck + 0.3), (u, deck + 1.15), 0.08, color * 0.8)
        if steel and k < posts - 1:
            f.line((u, deck + 0.35), (u + span / max(posts - 1, 1), deck + 1.1), 0.05, color * 0.8)
    piers = max(2, int(span / 5) + 1)
    for k in range(piers):
        u = -s2 + 0.3 + k * (span - 0.6) / (piers - 1)
        f.rect(u - 0.15, -0.1, u + 0.15, deck, color * 0.7, 0.1)


PAINTERS = {
    "vehicle": paint_vehicle, "building": paint_building, "person": paint_person,
    "container/generic-object": paint_container, "picnic-table": paint_picnic_table,
    "bicycle": paint_bicycle, "bridge": paint_bridge,
}

# real-world height (m) used to choose distances so that sizes span tiny .. frame-filling
TYPICAL_HEIGHT = {
    "vehicle": 1.6, "building": 4.5, "person": 1.75, "container/generic-object": 0.9,
    "picnic-table": 0.8, "bicycle": 1.0, "bridge": 2.0,
}
KIND_WEIGHTS = {
    "vehicle": 0.2, "building": 0.14, "person": 0.22, "container/generic-object": 0.18,
    "picnic-table": 0.1, "bicycle": 0.09, "bridge": 0.07,
}
