"""``render_novel_scene``: an in-distribution world scene with 1-3 anomalies of kinds the world never makes.

The ID scene is the world's own: the same random streams and drawing calls as
:func:`anomsynth.world.scene.render_scene` with ``allow_anomalies=False`` (with no novel object the
two images are identical). Novel objects (:mod:`anomsynth.world.novel_kinds`) are inserted into
the far-to-near drawing order, so nearer trees, bushes and the foreground grass hide parts of them,
and are painted on the anomalous layer only: the clean twin is the ID scene (plus the vegetation
sometimes placed in front of an object) and differs from the image exactly at the object pixels.
The shared per-pixel light, vignette and sensor noise are applied to both layers.
"""

from __future__ import annotations

import numpy as np

from anomsynth.data.classes import RUGD_CLASSES
from anomsynth.errors import AnomsynthError
from anomsynth.world import objects
from anomsynth.world.canvas import Canvas
from anomsynth.world.layout import World
from anomsynth.world.novel_kinds import KINDS
from anomsynth.world.novel_parts import GENERIC_OBJECT
from anomsynth.world.objects import Item
from anomsynth.world.scene import (
    MIN_SIDE,
    Scene,
    finish,
    off_trail,
    paint_background,
    paint_foreground_grass,
    shown_items,
    start_scene,
)

NOVEL_KINDS = tuple(KINDS)
SCREEN_EXTENT = (0.1, 0.9)  # an object's largest size on screen, fraction of the frame height
OCCLUDER_CHANCE = 0.3
COUNT_WEIGHTS = (0.5, 0.3, 0.2)  # 1, 2 or 3 objects per frame


def random_kinds(rng: np.random.Generator) -> list[str]:
    """1-3 novel kinds (probabilities COUNT_WEIGHTS), each uniform over NOVEL_KINDS."""
    count = 1 + int(rng.choice(3, p=COUNT_WEIGHTS))
    return [NOVEL_KINDS[int(rng.integers(len(NOVEL_KINDS)))] for _ in range(count)]


def layout_novel(world: World, rng: np.random.Generator, kinds: list[str]) -> tuple[list[Item], list[Item]]:
    """One item per kind (sizes log-uniform on screen) and the vegetation that partly hides some."""
    found, occluders = [], []
    nearest = max(world.cam_height / (1.05 - world.horizon), 1.0)  # foot no lower than the frame bottom
    for index, kind in enumerate(kinds):
        low, high = KINDS[kind][1]
        extent = float(rng.uniform(low, high))
        screen = float(np.exp(rng.uniform(*np.log(SCREEN_EXTENT))))
        z = max(extent / screen, nearest)
        lateral = world.lateral_at(float(rng.uniform(0.08, 0.92)) * world.canvas.aspect, z)
        if rng.random() < 0.5:
            lateral = off_trail(world, rng, lateral, z, 0.3)
        item = Item(RUGD_CLASSES[GENERIC_OBJECT], float(lateral), float(z), int(rng.integers(2**31)),
                    anomaly=index, params={"novel": kind, "extent": extent, "occluded": False})
        if rng.random() < OCCLUDER_CHANCE:
            oz = z * rng.uniform(0.6, 0.95)
            size = extent * rng.uniform(0.25, 0.6)
            shift = rng.normal(0, 0.5) * extent
            occluder = str(rng.choice(["bush", "tuft"]))
            params = {"size": size} if occluder == "bush" else {"height": min(size * 1.3, 0.7), "spread": size * 1.5}
            occluders.append(Item(occluder, float(lateral * oz / z + shift), float(oz), int(rng.integers(2**31)),
                                  params=params))
            item.params["occluded"] = True
        found.append(item)
    return found, occluders


def visible_novel(canvas: Canvas, items: list[Item], looks: dict[int, dict]) -> list[dict]:
    """Manifest records of the objects that show: class, novel kind, bbox ``[x0, y0, x1, y1)``, pixels."""
    return [{
        "class": item.kind, "class_id": GENERIC_OBJECT, "novel_kind": item.params["novel"], **looks[item.anomaly],
        "bbox": bbox, "pixels": count, "fraction": round(count / canvas.owner.size, 5),
        "distance_m": round(item.z, 2), "extent_m": round(item.params["extent"], 2),
        "vegetation_in_front": bool(item.params["occluded"]),
    } for item, count, bbox in shown_items(canvas, items)]


def render_novel_scene(seed: int, size: tuple[int, int] = (64, 80), kinds: list[str] | None = None) -> Scene:
    """World scene ``seed`` at ``size = (H, W)`` with one novel object per entry of ``kinds``.

    ``kinds=None`` draws 1-3 random kinds. Deterministic in ``(seed, size, kinds)``. The returned
    :class:`Scene`'s ``objects`` are the visible novel objects (see :func:`visible_novel`).
    """
    height, width = (int(v) for v in size)
    if min(height, width) < MIN_SIDE:
        raise AnomsynthError(f"scene size {height}x{width} is too small; each side must be >= {MIN_SIDE}")
    world, rng, props, creek, novel_seq, finish_seq = start_scene(height, width, seed)
    canvas, kind, horizon = world.canvas, world.kind, world.horizon

    novel_rng = np.random.default_rng(novel_seq)
    if kinds is None:
        kinds = random_kinds(novel_rng)
    unknown = [k for k in kinds if k not in KINDS]
    if unknown:
        raise AnomsynthError(f"unknown novel kind {unknown[0]!r}; choose from {', '.join(NOVEL_KINDS)}")
    found, occluders = layout_novel(world, novel_rng, list(kinds))

    paint_background(world, rng, creek if kind == "creek" else None)
    looks = {}
    for item in sorted(props + found + occluders, key=lambda item: -item.z):
        if item.anomaly is None:
            objects.PAINTERS[item.kind](world, item)
        else:
            looks[item.anomaly] = KINDS[item.params["novel"]][0](world, item)
    paint_foreground_grass(world, rng)
    image, clean = finish(world, np.random.default_rng(finish_seq))
    info = {"seed": int(seed), "kind": kind, "season": world.look.season, "horizon": round(horizon, 3),
            "trail": world.trail.material if world.trail.present else None, "n_laid_out": len(found)}
    return Scene(image, canvas.label.copy(), clean, canvas.clean_label.copy(),
                 visible_novel(canvas, found, looks), info)
