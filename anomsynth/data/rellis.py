"""RELLIS-3D reader (camera frames with label-id PNGs and the published split lists).

Layout under ``root``::

    <seq>/pylon_camera_node/<frame>.jpg            RGB frames
    <seq>/pylon_camera_node_label_id/<frame>.png   label ids (see classes.RELLIS_CLASSES)
    train.lst, val.lst, test.lst                   one frame per line: "IMAGE LABEL" paths
                                                   relative to root (or just IMAGE)

An image is OOD when at least ``RELLIS_OOD_MIN_FRACTION`` (0.025 %) of its pixels are of the
OOD classes (vehicle, person, barrier, rubble); the ID images of ``train`` train the model.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from anomsynth.data.classes import RELLIS_CLASSES, RELLIS_OOD_MIN_FRACTION, rellis_ood_mask
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import load_image

IMAGE_DIR = "pylon_camera_node"
LABEL_DIR = "pylon_camera_node_label_id"
SPLITS = ("train", "val", "test")
N_IDS = 256


@dataclass
class RellisSample:
    """One frame: ``image`` (3, H, W) float32 in [0, 1], ``label`` (H, W) int64 RELLIS ids."""

    name: str
    sequence: str
    image: torch.Tensor
    label: np.ndarray


def label_path_for(image_path: str) -> str:
    """``<seq>/pylon_camera_node/x.jpg`` -> ``<seq>/pylon_camera_node_label_id/x.png``."""
    p = Path(image_path)
    if p.parent.name != IMAGE_DIR:
        raise AnomsynthError(f"{image_path} is not under a {IMAGE_DIR}/ folder")
    return str(p.parent.parent / LABEL_DIR / (p.stem + ".png"))


def read_split(root: str | Path, split: str) -> list[tuple[str, str]]:
    """(image, label) paths relative to ``root`` of ``<split>.lst``."""
    if split not in SPLITS:
        raise AnomsynthError(f"unknown RELLIS-3D split {split!r}; choose one of {', '.join(SPLITS)}")
    path = Path(root) / f"{split}.lst"
    if not path.is_file():
        raise AnomsynthError(f"{root} is not in RELLIS-3D's layout: missing split list {path.name}")
    pairs = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) > 2:
            raise AnomsynthError(f"{path} line {number}: expected 'IMAGE [LABEL]', got {line!r}")
        image = parts[0]
        label = parts[1] if len(parts) == 2 else label_path_for(image)
        pairs.append((image, label))
    return pairs


def load_label(path: str | Path) -> np.ndarray:
    """Label-id PNG -> (H, W) int64; AnomsynthError naming an id that is not a RELLIS class."""
    path = Path(path)
    if not path.is_file():
        raise AnomsynthError(f"no such label file: {path}")
    try:
        with Image.open(path) as image:
            if image.mode not in ("L", "P", "I", "I;16"):
                image = image.convert("L")
            label = np.asarray(image).astype(np.int64)
    except OSError as error:
        raise AnomsynthError(f"{path} is not a readable image ({error})") from None
    if label.ndim != 2:
        raise AnomsynthError(f"{path}: label must be a single-channel image, got shape {label.shape}")
    unknown = np.setdiff1d(np.unique(label), np.array(sorted(RELLIS_CLASSES)))
    if len(unknown):
        raise AnomsynthError(f"{path}: label id {int(unknown[0])} is not a RELLIS-3D class id")
    return label


def is_ood_image(label: np.ndarray, min_fraction: float = RELLIS_OOD_MIN_FRACTION) -> bool:
    """True when at least ``min_fraction`` of the pixels of ``label`` are OOD."""
    return bool(rellis_ood_mask(label).mean() >= min_fraction) if label.size else False


class RellisDataset:
    """Frames of one split list. ``dataset[i]`` -> :class:`RellisSample`."""

    class_names = RELLIS_CLASSES

    def __init__(self, root: str | Path, split: str = "test"):
        self.root = Path(root)
        self.split = split
        self.items = read_split(self.root, split)

    def __len__(self) -> int:
        return len(self.items)

    def name(self, index: int) -> str:
        image, _ = self.items[index]
        p = Path(image)
        return f"{p.parent.parent.name}_{p.stem}"

    def names(self) -> list[str]:
        return [self.name(i) for i in range(len(self))]

    def paths(self, index: int) -> tuple[Path, Path]:
        image, label = self.items[index]
        return self.root / image, self.root / label

    def load_label(self, index: int) -> np.ndarray:
        return load_label(self.paths(index)[1])

    def __getitem__(self, index: int) -> RellisSample:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        image_path, label_path = self.paths(index)
        if not image_path.is_file():
            raise AnomsynthError(f"no such frame: {image_path}")
        image = load_image(image_path)
        label = load_label(label_path)
        if tuple(label.shape) != tuple(image.shape[1:]):
            raise AnomsynthError(f"{label_path} is {label.shape[1]}x{label.shape[0]} but its frame is "
                                 f"{image.shape[2]}x{image.shape[1]}")
        return RellisSample(self.name(index), Path(self.items[index][0]).parent.parent.name, image, label)


def training_frames(root: str | Path, split: str = "train") -> list[Path]:
    """In-distribution frames of ``split`` (labels are read; OOD images left out)."""
    dataset = RellisDataset(root, split)
    return [dataset.paths(i)[0] for i in range(len(dataset)) if not is_ood_image(dataset.load_label(i))]


__all__ = ["RellisDataset", "RellisSample", "read_split", "load_label", "is_ood_image", "training_frames",
           "label_path_for", "IMAGE_DIR", "LABEL_DIR"]
