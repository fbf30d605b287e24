"""Background layers drawn before any object: sky, distant tree line, ground and trail."""

from __future__ import annotations

import numpy as np

from anomsynth.data.classes import RUGD_ID
from anomsynth.world.layout import World
from anomsynth.world.palette import FOLIAGE, GROUND, jitter


def smoothstep(a: float, b: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - a) / (b - a), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def paint_sky(world: World) -> None:
    """Whole frame: vertical gradient, clouds and sun glare, labelled sky."""
    c, look, noise = world.canvas, world.look, world.noise
    region = c.region(0, 0, c.aspect, 1)
    y, x = region.y, region.x
    t = np.clip((world.horizon - y) / (world.horizon + 0.3), 0.0, 1.0) ** 0.6  # (H, 1)
    sky = look.horizon * (1 - t[..., None]) + look.zenith * t[..., None]  # (H, 1, 3)
    clouds = noise.fractal(x * 0.8, y * 2.5, 1.5, 4, 0.55, channel=1)  # (H, W)
    threshold = 0.25 - 0.6 * look.overcast
    cover = smoothstep(threshold, threshold + 0.45, clouds)[..., None]
    shade = 0.88 + 0.12 * noise.fractal(x, y * 2, 3.0, 2, channel=2)[..., None]
    cloud_color = np.array([0.93, 0.93, 0.94], np.float32) * shade
    sky = sky * (1 - cover * 0.9) + cloud_color * cover * 0.9
    sx, sy = look.sun
    glare = np.exp(-((x - sx) ** 2 + (y - sy) ** 2) / 0.04) * look.sun_strength
    sky = sky + glare[..., None] * np.array([1.0, 0.97, 0.9], np.float32)
    c.paint(region, np.ones((y.shape[0], x.shape[1]), bool), np.clip(sky, 0, 1), RUGD_ID["sky"])


def paint_tree_line(world: World, rng: np.random.Generator, height: float, distance: float,
                    channel: int) -> None:
    """A band of distant forest whose ragged top is ``height`` units above the horizon."""
    c, noise, look = world.canvas, world.noise, world.look
    top = world.horizon - height * 1.5
    region = c.region(0, top, c.aspect, world.horizon + 0.02)
    if region.empty:
        return
    x, y = region.x, region.y
    profile = 0.55 + 0.45 * noise.fractal(x, np.float32(channel * 7.3), 2.5, 3, channel=channel)
    crowns = 0.12 * np.abs(noise.fractal(x, np.float32(channel * 3.1), 30.0, 2, channel=channel + 1))
    edge = world.horizon - height * (profile + crowns)  # (1, w)
    mask = (y >= edge) & (y <= world.horizon + 0.02)
    palette = FOLIAGE[look.season]
    base = jitter(rng, palette[rng.integers(len(palette))], 0.1) * 0.8
    clumps = world.texture(region, 22.0, channel=channel + 2, gain=0.6)
    depth_shade = 1.0 - 0.35 * np.clip((y - edge) / max(height, 1e-3), 0, 1)
    color = base * (0.8 + 0.35 * clumps[..., None]) * depth_shade[..., None]
    color = look.haze(color, distance)
    c.paint(region, mask, np.clip(color, 0, 1), RUGD_ID["tree"])


# texture amplitudes per ground material: (patch, fine, speckle, blade) fields
_AMPLITUDE = {
    "grass": (0.22, 0.15, 0.06, 0.4), "dirt": (0.15, 0.18, 0.1, 0.0), "sand": (0.08, 0.1, 0.05, 0.0),
    "gravel": (0.1, 0.12, 0.4, 0.0), "mulch": (0.18, 0.35, 0.2, 0.05), "rock-bed": (0.2, 0.55, 0.15, 0.0),
    "asphalt": (0.06, 0.06, 0.1, 0.0), "concrete": (0.05, 0.05, 0.07, 0.0), "water": (0.08, 0.15, 0.0, 0.0),
}


def ground_materials(world: World, rng: np.random.Generator) -> tuple[str, str]:
    """Main and patch ground materials for the scene kind."""
    options = {
        "forest": [("mulch", "grass"), ("dirt", "mulch"), ("grass", "mulch"), ("dirt", "grass")],
        "meadow": [("grass", "dirt"), ("grass", "grass"), ("grass", "sand")],
        "park": [("grass", "dirt"), ("grass", "mulch"), ("grass", "grass")],
        "creek": [("grass", "rock-bed"), ("rock-bed", "sand"), ("mulch", "rock-bed")],
    }[world.kind]
    return options[rng.integers(len(options))]


def paint_ground(world: World, rng: np.random.Generator, water: tuple[float, float] | None) -> None:
    """Ground below the horizon in perspective: main material, patches, trail, optional creek.

    ``water`` = (centre distance, half depth) in metres of a creek crossing the view, or None.
    """
    c, noise, look, trail = world.canvas, world.noise, world.look, world.trail
    region = c.region(0, world.horizon, c.aspect, 1)
    rows = region.y > world.horizon  # (h, 1)
    y, x = region.y, region.x
    z = world.cam_height / np.maximum(y - world.horizon, 1e-4)  # (h, 1) metres
    z = np.minimum(z, 400.0)
    lateral = (x - world.cx) * z  # (h, w)
    zz = np.broadcast_to(z, lateral.shape)

    main, patch = ground_materials(world, rng)
    patchiness = noise.fractal(lateral * 0.25, zz * 0.25, 1.0, 2, channel=3)
    ids = np.where(patchiness > rng.uniform(0.05, 0.45), RUGD_ID[patch], RUGD_ID[main]).astype(np.uint8)

    rut = np.zeros(lateral.shape, np.float32)
    if trail.present:
        d = np.abs(lateral - trail.centre(zz))
        edge = trail.half_width * (1 + 0.22 * noise.fractal(lateral, zz, 1.2, 2, channel=4))
        ids = np.where(d < edge, RUGD_ID[trail.material], ids)
        if trail.centre_strip:
            strip = trail.half_width * 0.22 * (1 + 0.5 * noise.fractal(lateral, zz, 3.0, 1, channel=5))
            ids = np.where(d < strip, RUGD_ID["grass"], ids)
        rut = np.exp(-(((d - 0.55 * trail.half_width) / (0.12 * trail.half_width)) ** 2)) * (d < edge)
    if water is not None:
        centre, half = water
        wobble = 1 + 0.35 * noise.fractal(lateral * 0.2, np.float32(0.5), 1.0, 2, channel=6)
        ids = np.where(np.abs(zz - centre) < half * wobble, RUGD_ID["water"], ids)
    ids = np.where(rows, ids, RUGD_ID["sky"]).astype(np.uint8)

    base = np.zeros((len(RUGD_ID), 3), np.float32)
    amplitude = np.zeros((len(RUGD_ID), 4), np.float32)
    for name, color in GROUND.items():
        base[RUGD_ID[name]] = jitter(rng, color, 0.08)
        amplitude[RUGD_ID[name]] = _AMPLITUDE[name]
    base[RUGD_ID["grass"]] = jitter(rng, look.grass(), 0.08)
    amplitude[RUGD_ID["grass"]] = _AMPLITUDE["grass"]
    base[RUGD_ID["water"]] = base[RUGD_ID["water"]] * 0.6 + look.horizon * 0.4

    fade = 1.0 / (1.0 + zz / 25.0)
    extra = int(np.clip(np.log2(c.height / 64.0), 0, 2))  # finer octaves at higher resolution
    fields = np.stack([
        noise.fractal(lateral, zz, 0.4, 2, channel=7),
        noise.fractal(lateral, zz, 3.0, 2 + extra, channel=8) * fade,
        noise.fractal(lateral, zz, 16.0, 1 + extra, 0.6, channel=9) * fade,
        noise.fractal(lateral * 3.0, zz * 0.6, 6.0, 2 + extra, 0.6, channel=10) * fade,
    ], axis=-1)  # (h, w, 4)
    gain = 1.0 + np.einsum("hwk,hwk->hw", amplitude[ids], fields)
    gain = gain * (1.0 - 0.3 * rut * (ids != RUGD_ID["grass"]))
    color = base[ids] * gain[..., None]
    yellow = np.array([0.55, 0.5, 0.25], np.float32)
    dry = np.clip(fields[..., 0:1] * 0.6, 0, 1) * (ids == RUGD_ID["grass"])[..., None]
    color = color * (1 - dry) + yellow * dry
    haze = (1.0 - np.exp(-zz / look.fog_distance))[..., None]
    color = color * (1 - haze) + look.horizon * haze
    c.paint(region, rows & np.ones(lateral.shape, bool), np.clip(color, 0, 1), ids)
