"""A sample grid of the novel kinds: one frame per kind, upscaled, the object's mask outlined."""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw

from anomsynth.world.dataset import image_seed
from anomsynth.world.novel import NOVEL_KINDS, render_novel_scene

OUTLINE = (255, 0, 255)
CAPTION = 12  # caption strip height, pixels


def outline(mask: np.ndarray) -> np.ndarray:
    """Pixels just outside a (H, W) bool mask (4-neighbourhood) -> (H, W) bool."""
    grown = mask.copy()
    grown[1:] |= mask[:-1]
    grown[:-1] |= mask[1:]
    grown[:, 1:] |= mask[:, :-1]
    grown[:, :-1] |= mask[:, 1:]
    return grown & ~mask


def kind_tile(kind: str, size: tuple[int, int], seed: int, scale: int, min_fraction: float) -> np.ndarray:
    """The first scene of ``kind`` (seeds from ``seed``) whose object covers ``min_fraction`` of the
    frame, upscaled ``scale`` times with the mask outlined -> (H * scale, W * scale, 3) uint8."""
    for attempt in range(100):
        scene = render_novel_scene(image_seed(seed, f"gallery/{kind}", attempt), size, kinds=[kind])
        if scene.objects and scene.objects[0]["fraction"] >= min_fraction:
            break
    image = np.repeat(np.repeat(scene.image, scale, 0), scale, 1)
    mask = np.repeat(np.repeat(scene.label != scene.clean_label, scale, 0), scale, 1)
    image[outline(mask)] = OUTLINE
    return image


def kind_grid(size: tuple[int, int] = (64, 80), seed: int = 0, columns: int = 7, scale: int = 2,
              min_fraction: float = 0.03) -> np.ndarray:
    """One captioned tile per novel kind, ``columns`` per row -> (rows * (H*scale + 12), ...) uint8."""
    tiles = []
    for kind in NOVEL_KINDS:
        tile = Image.fromarray(kind_tile(kind, size, seed, scale, min_fraction))
        framed = Image.new("RGB", (tile.width, tile.height + CAPTION), (255, 255, 255))
        framed.paste(tile, (0, 0))
        ImageDraw.Draw(framed).text((2, tile.height), kind, fill=(0, 0, 0))
        tiles.append(np.asarray(framed))
    blank = np.full_like(tiles[0], 255)
    tiles += [blank] * (-len(tiles) % columns)
    rows = [np.concatenate(tiles[i:i + columns], 1) for i in range(0, len(tiles), columns)]
    return np.concatenate(rows, 0)


def save_kind_grid(path, **options) -> None:
    """Write :func:`kind_grid` as a palette PNG (small file)."""
    Image.fromarray(kind_grid(**options)).quantize(256).save(path, optimize=True)
