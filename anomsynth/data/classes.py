"""Class tables: RUGD (24 classes + void, colour-coded annotations) and RELLIS-3D (compact ids).

Labels are ``(H, W)`` integer arrays of class ids; annotations are ``(H, W, 3)`` uint8 colour
images in the dataset's palette.
"""

from __future__ import annotations

import numpy as np

from anomsynth.errors import AnomsynthError

RUGD_CLASSES = (
    "void", "dirt", "sand", "grass", "tree", "pole", "water", "sky", "vehicle",
    "container/generic-object", "asphalt", "gravel", "building", "mulch", "rock-bed", "log",
    "bicycle", "person", "fence", "bush", "sign", "rock", "bridge", "concrete", "picnic-table",
)

RUGD_PALETTE = np.array(
    [
        [0, 0, 0], [108, 64, 20], [255, 229, 204], [0, 102, 0], [0, 255, 0], [0, 153, 153],
        [0, 128, 255], [0, 0, 255], [255, 255, 0], [255, 0, 127], [64, 64, 64], [255, 128, 0],
        [255, 0, 0], [153, 76, 0], [102, 102, 0], [102, 0, 0], [0, 255, 128], [204, 153, 255],
        [102, 0, 204], [255, 153, 204], [0, 102, 102], [153, 204, 255], [102, 255, 255],
        [101, 101, 11], [114, 85, 47],
    ],
    dtype=np.uint8,
)  # (25, 3), row i = colour of class id i

RUGD_ID = {name: index for index, name in enumerate(RUGD_CLASSES)}

RUGD_OOD_CLASSES = (
    "vehicle", "container/generic-object", "building", "bicycle", "person", "bridge", "picnic-table",
)
RUGD_OOD_CLASSES_WITH_WATER = RUGD_OOD_CLASSES + ("water",)  # the paper's appendix variant


def ood_class_ids(include_water: bool = False) -> tuple[int, ...]:
    """Ids of RUGD's out-of-distribution classes (optionally with water)."""
    names = RUGD_OOD_CLASSES_WITH_WATER if include_water else RUGD_OOD_CLASSES
    return tuple(sorted(RUGD_ID[name] for name in names))


def ood_lookup(include_water: bool = False) -> np.ndarray:
    """``(256,)`` bool table: ``table[id]`` is True for an OOD class id."""
    table = np.zeros(256, dtype=bool)
    table[list(ood_class_ids(include_water))] = True
    return table


def _check_label(label: np.ndarray, n_classes: int) -> np.ndarray:
    label = np.asarray(label)
    if label.ndim != 2 or not np.issubdtype(label.dtype, np.integer):
        raise AnomsynthError(f"label must be an (H, W) integer array, got {label.dtype} {label.shape}")
    if label.size and (label.min() < 0 or label.max() >= n_classes):
        raise AnomsynthError(
            f"label has ids outside 0..{n_classes - 1} (min {label.min()}, max {label.max()})"
        )
    return label


def labels_to_colors(label: np.ndarray, palette: np.ndarray = RUGD_PALETTE) -> np.ndarray:
    """``(H, W)`` class ids -> ``(H, W, 3)`` uint8 palette colours."""
    label = _check_label(label, len(palette))
    return palette[label]


def _pack(rgb: np.ndarray) -> np.ndarray:
    """``(..., 3)`` uint8 -> ``(...)`` int64 code ``R << 16 | G << 8 | B``."""
    rgb = rgb.astype(np.int64)
    return (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]


def colors_to_labels(rgb: np.ndarray, palette: np.ndarray = RUGD_PALETTE) -> np.ndarray:
    """``(H, W, 3)`` uint8 annotation colours -> ``(H, W)`` int64 class ids.

    Raises AnomsynthError naming the first colour (in raster order) that is not in the palette.
    """
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] < 3:
        raise AnomsynthError(f"annotation must be an (H, W, 3) colour image, got shape {rgb.shape}")
    codes = _pack(rgb[..., :3])
    keys = _pack(np.asarray(palette))
    order = np.argsort(keys)
    sorted_keys = keys[order]
    position = np.clip(np.searchsorted(sorted_keys, codes), 0, len(keys) - 1)
    known = sorted_keys[position] == codes
    if not known.all():
        row, col = np.argwhere(~known)[0]
        colour = tuple(int(v) for v in rgb[row, col, :3])
        raise AnomsynthError(
            f"annotation colour {list(colour)} at pixel (row {row}, col {col}) is not in the palette"
        )
    return order[position].astype(np.int64)


def ood_mask(label: np.ndarray, include_water: bool = False) -> np.ndarray:
    """``(H, W)`` RUGD class ids -> ``(H, W)`` bool, True where the class is OOD."""
    label = _check_label(label, len(RUGD_CLASSES))
    return ood_lookup(include_water)[label]


# RELLIS-3D, compact ids after the authors' mapping of the raw label ids (gaps are unused ids).
RELLIS_CLASSES = {
    0: "void", 1: "dirt", 3: "grass", 4: "tree", 5: "pole", 6: "water", 7: "sky", 8: "vehicle",
    9: "object", 10: "asphalt", 12: "building", 15: "log", 17: "person", 18: "fence", 19: "bush",
    23: "concrete", 27: "barrier", 31: "puddle", 33: "mud", 34: "rubble",
}
RELLIS_OOD_CLASSES = ("vehicle", "person", "barrier", "rubble")
RELLIS_OOD_IDS = tuple(i for i, name in RELLIS_CLASSES.items() if name in RELLIS_OOD_CLASSES)
RELLIS_OOD_MIN_FRACTION = 0.00025  # an image is OOD when >= 0.025% of its pixels are OOD


def rellis_ood_mask(label: np.ndarray) -> np.ndarray:
    """``(H, W)`` RELLIS-3D compact ids -> ``(H, W)`` bool OOD mask."""
    table = np.zeros(256, dtype=bool)
    table[list(RELLIS_OOD_IDS)] = True
    label = np.asarray(label)
    return table[np.clip(label, 0, 255)]
