"""Building blocks of the novel anomalies: colours, shading and surface patterns (their frame:
:class:`~anomsynth.world.object_frame.ObjectFrame`).

Novel objects are painted like the world's anomalies (hard-edged, on the anomalous layer only,
hazed with distance) but with what the world never uses: saturated colours, printed patterns,
smooth gradients, high-frequency textures and exact geometric shapes. Their pixels are labelled
``container/generic-object`` (a RUGD OOD class). Surface coordinates are in metres, so an
object looks the same at any resolution.
"""

from __future__ import annotations

import numpy as np

from anomsynth.data.classes import RUGD_ID
from anomsynth.world.canvas import Region
from anomsynth.world.layout import World
from anomsynth.world.objects import Item
from anomsynth.world.palette import FOLIAGE, GROUND, jitter

GENERIC_OBJECT = RUGD_ID["container/generic-object"]

# colours the world's palette never reaches (RGB in [0, 1])
SATURATED = {
    "orange": (1.0, 0.42, 0.0), "magenta": (0.95, 0.08, 0.72), "cyan": (0.0, 0.85, 0.95),
    "white": (0.97, 0.97, 0.96), "yellow": (1.0, 0.88, 0.0), "red": (0.93, 0.04, 0.08),
    "blue": (0.05, 0.25, 1.0), "lime": (0.5, 1.0, 0.08), "purple": (0.5, 0.08, 0.9),
}
BLACK = (0.05, 0.05, 0.06)
ROCK_GREYS = [(0.45, 0.44, 0.42), (0.5, 0.46, 0.4), (0.36, 0.36, 0.35)]
LIGHT = np.array([-0.45, 0.7, 0.55]) / np.linalg.norm([-0.45, 0.7, 0.55])  # (x right, y up, z to camera)


def saturated(rng: np.random.Generator, exclude: tuple[str, ...] = ()) -> tuple[str, np.ndarray]:
    """A random saturated colour: (name, (3,) float32), slightly jittered."""
    names = [n for n in SATURATED if n not in exclude]
    name = names[int(rng.integers(len(names)))]
    return name, jitter(rng, SATURATED[name], 0.03)


def scene_colours(world: World, rng: np.random.Generator) -> list[np.ndarray]:
    """The scene's own natural colours (grass, foliage, ground): for camouflaged objects."""
    colours = [world.look.grass(), np.asarray(GROUND[world.trail.material], np.float32)]
    colours += [np.asarray(c, np.float32) for c in FOLIAGE[world.look.season]]
    return [jitter(rng, c, 0.06) for c in colours]


def described(style: str, look: str, texture: str, colours) -> dict:
    """A painter's manifest description of the object it drew."""
    return {"style": style, "look": look, "texture": texture, "colours": list(colours)}


def lambert(nx, ny, nz, ambient: float = 0.45) -> np.ndarray:
    """Diffuse shading of unit normals (x right, y up, z toward the camera) -> same shape."""
    return ambient + (1 - ambient) * np.clip(nx * LIGHT[0] + ny * LIGHT[1] + nz * LIGHT[2], 0, 1)


def highlight(nx, ny, nz, power: float = 30.0) -> np.ndarray:
    """Specular highlight (Blinn) of unit normals for a viewer on +z -> same shape, [0, 1]."""
    half = LIGHT + np.array([0.0, 0.0, 1.0])
    half = half / np.linalg.norm(half)
    return np.clip(nx * half[0] + ny * half[1] + nz * half[2], 0, 1) ** power


def stripes(coordinate: np.ndarray, period: float, duty: float = 0.5) -> np.ndarray:
    """Bool stripes: True on the first ``duty`` of each ``period`` of ``coordinate``."""
    return np.mod(coordinate / max(period, 1e-9), 1.0) < duty


def cells(rng: np.random.Generator, u: np.ndarray, v: np.ndarray, cell: float, n_values: int,
          size: int = 64) -> np.ndarray:
    """Random integer in [0, n_values) per square cell of side ``cell`` over (u, v) -> (h, w)."""
    table = rng.integers(n_values, size=(size, size))
    i = np.floor(u / max(cell, 1e-9)).astype(np.int64) % size
    j = np.floor(v / max(cell, 1e-9)).astype(np.int64) % size
    return table[np.broadcast_to(j, np.broadcast(u, v).shape), np.broadcast_to(i, np.broadcast(u, v).shape)]


def mix(a, b, t: np.ndarray) -> np.ndarray:
    """Linear blend of colours ``a`` and ``b`` (3,) by ``t`` (h, w) -> (h, w, 3)."""
    t = np.asarray(t, np.float32)[..., None]
    return np.asarray(a, np.float32) * (1 - t) + np.asarray(b, np.float32) * t


def choose(mask: np.ndarray, colour_true, colour_false) -> np.ndarray:
    """Per-pixel choice between two colours (3,) or (h, w, 3) -> (h, w, 3)."""
    return np.where(mask[..., None], np.asarray(colour_true, np.float32), np.asarray(colour_false, np.float32))


def ground_coordinates(world: World, region: Region, item: Item,
                       angle: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ground-plane coordinates (metres, rotated by ``angle``) of a region's pixels around the
    item's foot -> (a, c, below): ``a`` across, ``c`` along, ``below`` True under the horizon."""
    dy = region.y - world.horizon
    below = np.broadcast_to(dy > 1e-4, (region.y.shape[0], region.x.shape[1]))
    z = world.cam_height / np.maximum(dy, 1e-4)
    lateral = (region.x - world.cx) * z
    gx, gz = lateral - item.lateral, np.broadcast_to(z - item.z, lateral.shape)
    cos, sin = np.cos(angle), np.sin(angle)
    return cos * gx + sin * gz, -sin * gx + cos * gz, below
