"""``render_scene``: a procedural off-road frame from a small ground robot, with pixel labels.

Order of drawing: sky, distant tree lines, ground and trail, then every object far to near
(props and anomalies interleaved by depth), then foreground grass. Anomalies are painted on the
anomalous layer only, so the clean twin is the same scene without them and the two images differ
exactly at the visible anomaly pixels. Post-processing (light, exposure, vignette, sensor noise)
is per pixel and shared, so it keeps that property.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from anomsynth.data.classes import RUGD_CLASSES, RUGD_ID
from anomsynth.errors import AnomsynthError
from anomsynth.world import anomalies, objects
from anomsynth.world.background import paint_ground, paint_sky, paint_tree_line, smoothstep
from anomsynth.world.canvas import Canvas
from anomsynth.world.layout import Trail, World
from anomsynth.world.noise import Noise
from anomsynth.world.objects import Item
from anomsynth.world.palette import random_look

MIN_SIDE = 8
SCENE_KINDS = ("forest", "meadow", "park", "creek")
ANOMALY_COUNT_WEIGHTS = (0.2, 0.3, 0.25, 0.15, 0.1)  # 0..4 anomalies when n_anomalies is None


@dataclass
class Scene:
    """A rendered frame and its clean twin; arrays are (H, W, 3) uint8 images, (H, W) uint8 ids."""

    image: np.ndarray
    label: np.ndarray
    clean_image: np.ndarray
    clean_label: np.ndarray
    objects: list[dict] = field(default_factory=list)  # visible anomalies
    info: dict = field(default_factory=dict)  # scene kind, season, horizon, seed


def random_trail(rng: np.random.Generator, kind: str) -> Trail:
    materials = {
        "forest": (("dirt", "mulch", "gravel", "sand"), (0.5, 0.2, 0.2, 0.1)),
        "meadow": (("dirt", "gravel", "sand"), (0.6, 0.25, 0.15)),
        "park": (("asphalt", "concrete", "gravel", "dirt"), (0.3, 0.2, 0.3, 0.2)),
        "creek": (("dirt", "sand", "gravel"), (0.5, 0.3, 0.2)),
    }[kind]
    material = materials[0][rng.choice(len(materials[0]), p=materials[1])]
    return Trail(
        present=bool(rng.random() < 0.85),
        offset=float(rng.uniform(-1.0, 1.0)),
        slope=float(rng.uniform(-0.25, 0.25)),
        curve=float(rng.uniform(-0.012, 0.012)),
        half_width=float(rng.uniform(0.6, 1.8)),
        material=material,
        wiggle=float(rng.uniform(0, 0.8)),
        centre_strip=bool(material in ("dirt", "gravel") and rng.random() < 0.2),
    )


def off_trail(world: World, rng: np.random.Generator, lateral: float, z: float, margin: float) -> float:
    """Move a lateral position out of the trail (plus ``margin`` metres) if it is on it."""
    trail = world.trail
    if not trail.present:
        return lateral
    centre = float(trail.centre(z))
    if abs(lateral - centre) >= trail.half_width + margin:
        return lateral
    side = 1.0 if lateral >= centre else -1.0
    return centre + side * (trail.half_width + margin + rng.uniform(0, 2.5))


def random_ground_point(world: World, rng: np.random.Generator, z_range: tuple[float, float],
                        margin: float | None, spill: float = 0.1) -> tuple[float, float]:
    """(lateral, z): z log-uniform in ``z_range``, screen x uniform; off the trail unless margin None."""
    z = float(np.exp(rng.uniform(np.log(z_range[0]), np.log(z_range[1]))))
    x = rng.uniform(-spill, world.canvas.aspect + spill)
    lateral = world.lateral_at(x, z)
    if margin is not None:
        lateral = off_trail(world, rng, lateral, z, margin)
    return lateral, z


def layout_props(world: World, rng: np.random.Generator) -> list[Item]:
    """In-distribution props for the scene kind, in no particular order."""
    counts = {  # (trees, bushes, rocks, logs, tufts)
        "forest": ((8, 28), (4, 16), (0, 6), (0, 3), (0, 8)),
        "meadow": ((0, 6), (1, 10), (0, 5), (0, 2), (2, 12)),
        "park": ((2, 10), (1, 8), (0, 3), (0, 1), (0, 5)),
        "creek": ((4, 14), (2, 10), (2, 10), (0, 3), (0, 8)),
    }[world.kind]
    items: list[Item] = []

    def add(kind, lateral, z, **params):
        items.append(Item(kind, float(lateral), float(z), int(rng.integers(2**31)), params=params))

    n_trees, n_bushes, n_rocks, n_logs, n_tufts = (int(rng.integers(a, b + 1)) for a, b in counts)
    for _ in range(n_trees):
        add("tree", *random_ground_point(world, rng, (3.0, 70.0), margin=0.8, spill=0.3))
    if world.kind == "forest" or rng.random() < 0.2:  # near trees whose crowns close the top
        for _ in range(int(rng.integers(1, 4))):
            x = rng.choice(
                [rng.uniform(-0.2, 0.25), rng.uniform(world.canvas.aspect - 0.25, world.canvas.aspect + 0.2)]
            )
            z = rng.uniform(2.5, 6.0)
            add("tree", off_trail(world, rng, world.lateral_at(x, z), z, 0.6), z)
    for _ in range(n_bushes):
        add("bush", *random_ground_point(world, rng, (3.0, 45.0), margin=0.3))
    for _ in range(n_rocks):
        add("rock", *random_ground_point(world, rng, (2.0, 30.0), margin=-0.4 if rng.random() < 0.3 else 0.2))
    for _ in range(n_logs):
        add("log", *random_ground_point(world, rng, (3.0, 25.0), margin=0.3))
    for _ in range(n_tufts):
        add("tuft", *random_ground_point(world, rng, (2.0, 12.0), margin=0.1))
    for kind, chance, n in (("pole", 0.2, 2), ("sign", 0.12, 1)):
        if rng.random() < chance * (2.0 if world.kind == "park" else 1.0):
            for _ in range(int(rng.integers(1, n + 1))):
                add(kind, *random_ground_point(world, rng, (3.0, 35.0), margin=0.4))
    if world.trail.present and rng.random() < (0.4 if world.kind == "park" else 0.12):
        side = rng.choice([-1.0, 1.0])
        offset = world.trail.half_width + rng.uniform(0.8, 2.5)
        color = tuple(rng.uniform(0.8, 1.1) * np.array([(0.42, 0.32, 0.22), (0.5, 0.48, 0.45)][rng.integers(2)]))
        z, end = rng.uniform(2.5, 5.0), rng.uniform(12.0, 40.0)
        while z < end:
            nz = z + 2.5
            lateral = float(world.trail.centre(z)) + side * offset
            next_lateral = float(world.trail.centre(nz)) + side * offset
            add("fence", lateral, z, next=(next_lateral, nz), color=color)
            z = nz
    return items


def layout_anomalies(world: World, rng: np.random.Generator, n: int) -> tuple[list[Item], list[Item]]:
    """``n`` anomalies (sizes from tiny to frame-filling) and vegetation that partly hides some."""
    kinds = list(anomalies.KIND_WEIGHTS)
    weights = np.array(list(anomalies.KIND_WEIGHTS.values()))
    found, occluders = [], []
    nearest = world.cam_height / (1.05 - world.horizon)  # foot no lower than the frame bottom
    for index in range(n):
        kind = kinds[rng.choice(len(kinds), p=weights / weights.sum())]
        screen_height = np.exp(rng.uniform(np.log(0.05), np.log(0.85)))
        z = max(anomalies.TYPICAL_HEIGHT[kind] / screen_height, nearest, 1.2)
        x = rng.uniform(0.08, 0.92) * world.canvas.aspect
        lateral = world.lateral_at(x, z)
        if kind in ("building", "bridge") or rng.random() < 0.4:
            lateral = off_trail(world, rng, lateral, z, 1.0 if kind == "building" else 0.3)
        if kind == "bridge":
            lateral = world.lateral_at(rng.uniform(0.3, 0.7) * world.canvas.aspect, z)
        found.append(Item(kind, float(lateral), float(z), int(rng.integers(2**31)), anomaly=index))
        if rng.random() < 0.35:  # vegetation in front of it
            oz = z * rng.uniform(0.6, 0.95)
            shift = rng.normal(0, 0.6) * anomalies.TYPICAL_HEIGHT[kind]
            size = anomalies.TYPICAL_HEIGHT[kind] * rng.uniform(0.25, 0.6)
            occluder = rng.choice(["bush", "tuft"])
            params = {"size": size} if occluder == "bush" else {"height": min(size * 1.3, 0.7), "spread": size * 1.5}
            occluders.append(Item(str(occluder), float(lateral * oz / z + shift), float(oz),
                                  int(rng.integers(2**31)), params=params))
    return found, occluders


def paint_foreground_grass(world: World, rng: np.random.Generator) -> None:
    """Tall grass along the bottom edge, drawn last (it hides whatever is behind it)."""
    if rng.random() > 0.35:
        return
    c, noise = world.canvas, world.noise
    height = rng.uniform(0.04, 0.16)
    region = c.region(0, 1 - height * 2.2, c.aspect, 1)
    x, y = region.x, region.y
    body = height * (0.5 + 0.5 * noise.fractal(x, np.float32(3.3), 3.0, 2, channel=11))
    blades = height * 0.9 * np.abs(noise.fractal(x, np.float32(7.7), 45.0, 2, channel=12))
    mask = y >= 1 - body - blades
    base = world.look.grass() * rng.uniform(0.6, 0.9)
    streaks = noise.fractal(x * 4.0, y * 0.5, 30.0, 2, channel=13)
    color = base[None, None] * (0.85 + 0.35 * streaks + 0.3 * (1 - y) / height * 0.2)[..., None]
    c.paint(region, mask, np.clip(color, 0, 1), RUGD_ID["grass"])


def finish(world: World, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel light, exposure, vignette and sensor noise on both layers -> two uint8 images."""
    c, look = world.canvas, world.look
    x, y = c.xs, c.ys
    below = smoothstep(world.horizon - 0.05, world.horizon + 0.05, y)  # (H, 1)
    dapple = world.noise.fractal(x * 1.0, y * 2.5, 3.0, 3, channel=14)
    light = 1.0 + look.dapple * dapple * below
    r2 = ((x - c.aspect / 2) / c.aspect) ** 2 + (y - 0.5) ** 2
    vignette = 1.0 - rng.uniform(0.0, 0.5) * r2
    gain = (look.exposure * light * vignette)[..., None] * look.white_balance
    gamma = rng.uniform(0.85, 1.15)
    noise = rng.normal(0.0, rng.uniform(0.003, 0.02), c.image.shape).astype(np.float32)

    def develop(image: np.ndarray) -> np.ndarray:
        out = np.clip(image * gain, 0, 1) ** gamma + noise
        return np.clip(np.rint(out * 255), 0, 255).astype(np.uint8)

    return develop(c.image), develop(c.clean)


def shown_items(canvas: Canvas, items: list[Item]) -> list[tuple[Item, int, list[int]]]:
    """``(item, pixel count, bbox [x0, y0, x1, y1))`` of each laid-out anomaly that shows."""
    counts = np.bincount(canvas.owner.ravel() + 1, minlength=len(items) + 1)[1:]
    shown = []
    for item in items:
        count = int(counts[item.anomaly])
        if count:
            rows, cols = np.nonzero(canvas.owner == item.anomaly)
            shown.append((item, count, [int(cols.min()), int(rows.min()), int(cols.max()) + 1, int(rows.max()) + 1]))
    return shown


def visible_objects(canvas: Canvas, items: list[Item]) -> list[dict]:
    """Class, pixel bbox ``[x0, y0, x1, y1)`` and pixel count of each anomaly that shows."""
    return [{"class": item.kind, "class_id": RUGD_CLASSES.index(item.kind), "bbox": bbox, "pixels": count,
             "distance_m": round(item.z, 2)} for item, count, bbox in shown_items(canvas, items)]


SCENE_KIND_WEIGHTS = (0.4, 0.3, 0.15, 0.15)  # of SCENE_KINDS


def start_scene(height: int, width: int, seed: int):
    """The scene of ``seed`` before anything anomalous is laid out: ``(world, rng, props, creek,
    objects_seq, finish_seq)``. ``rng`` is the layout stream (it paints the background later),
    ``objects_seq`` seeds what a generator adds (the world's anomalies, or novel objects), and
    ``finish_seq`` the sensor finish. The world's and the novel generator's scenes share it, so a
    scene without objects is the same image in both."""
    layout_seq, objects_seq, noise_seq, finish_seq = np.random.SeedSequence(int(seed) & (2**63 - 1)).spawn(4)
    rng = np.random.default_rng(layout_seq)
    canvas = Canvas(height, width)
    horizon = float(rng.uniform(0.28, 0.55))
    kind = SCENE_KINDS[rng.choice(len(SCENE_KINDS), p=SCENE_KIND_WEIGHTS)]
    world = World(
        canvas=canvas, noise=Noise(np.random.default_rng(noise_seq)),
        look=random_look(rng, canvas.aspect, horizon), trail=random_trail(rng, kind),
        horizon=horizon, cam_height=float(rng.uniform(0.6, 1.1)), kind=kind,
    )
    props = layout_props(world, rng)
    creek = (float(rng.uniform(4, 25)), float(rng.uniform(0.6, 3.0)))
    return world, rng, props, creek, objects_seq, finish_seq


def paint_background(world: World, rng: np.random.Generator, water) -> None:
    """Sky, the far and near tree lines, and the ground (with ``water``: (distance, width) or None)."""
    paint_sky(world)
    paint_tree_line(world, rng, float(rng.uniform(0.02, 0.12)), 250.0, channel=20)
    if world.kind != "meadow" or rng.random() < 0.7:
        paint_tree_line(world, rng, float(rng.uniform(0.03, 0.3)), float(rng.uniform(60, 150)), channel=24)
    paint_ground(world, rng, water)


def render_scene(seed: int, size: tuple[int, int] = (64, 80), n_anomalies: int | None = None,
                 allow_anomalies: bool = True) -> Scene:
    """Render scene ``seed`` at ``size = (H, W)``; 0-4 random anomalies unless ``n_anomalies``.

    Deterministic in ``(seed, size, n_anomalies, allow_anomalies)``; the same seed at another size
    is the same scene (coordinates are continuous). ``allow_anomalies=False`` gives none.
    """
    height, width = (int(v) for v in size)
    if min(height, width) < MIN_SIDE:
        raise AnomsynthError(f"scene size {height}x{width} is too small; each side must be >= {MIN_SIDE}")
    if not allow_anomalies and n_anomalies:
        raise AnomsynthError("n_anomalies > 0 contradicts allow_anomalies=False")
    if n_anomalies is not None and not 0 <= n_anomalies <= 16:
        raise AnomsynthError(f"n_anomalies must be between 0 and 16, got {n_anomalies}")
    world, rng, props, creek, anomaly_seq, finish_seq = start_scene(height, width, seed)
    canvas, kind, horizon = world.canvas, world.kind, world.horizon

    arng = np.random.default_rng(anomaly_seq)
    if not allow_anomalies:
        n = 0
    elif n_anomalies is None:
        n = int(arng.choice(len(ANOMALY_COUNT_WEIGHTS), p=ANOMALY_COUNT_WEIGHTS))
    else:
        n = int(n_anomalies)
    found, occluders = layout_anomalies(world, arng, n)
    bridge = next((item for item in found if item.kind == "bridge"), None)
    if bridge is not None and arng.random() < 0.6:
        creek = (bridge.z + 0.8, float(arng.uniform(0.8, 2.5)))  # the creek it spans
    water = creek if (kind == "creek" or bridge is not None) else None

    paint_background(world, rng, water)
    for item in sorted(props + found + occluders, key=lambda item: -item.z):
        painter = anomalies.PAINTERS[item.kind] if item.anomaly is not None else objects.PAINTERS[item.kind]
        painter(world, item)
    paint_foreground_grass(world, rng)
    image, clean = finish(world, np.random.default_rng(finish_seq))
    info = {"seed": int(seed), "kind": kind, "season": world.look.season, "horizon": round(horizon, 3),
            "trail": world.trail.material if world.trail.present else None}
    return Scene(image, canvas.label.copy(), clean, canvas.clean_label.copy(),
                 visible_objects(canvas, found), info)
