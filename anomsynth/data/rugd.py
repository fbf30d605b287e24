"""Reader for datasets in RUGD's layout (the real RUGD, or the procedural world written like it).

Layout under ``root``::

    RUGD_frames-with-annotations/<scene>/<name>.png   RGB frames
    RUGD_annotations/<scene>/<name>.png               colour annotations (RUGD palette)
    RUGD_annotations/RUGD_annotation-colormap.txt     lines "id name R G B"
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from anomsynth.data.classes import RUGD_CLASSES, RUGD_PALETTE, colors_to_labels, ood_mask
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import load_image

FRAMES_DIR = "RUGD_frames-with-annotations"
ANNOTATIONS_DIR = "RUGD_annotations"
COLORMAP_FILE = "RUGD_annotation-colormap.txt"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")

TRAIN_SCENES = ("park-2", "trail", "trail-3", "trail-4", "trail-6", "trail-9", "trail-10",
                "trail-11", "trail-12", "trail-14", "trail-15")
VAL_SCENES = ("park-8", "trail-5")
TEST_SCENES = ("creek", "park-1", "trail-7", "trail-13")
SPLITS = {"train": TRAIN_SCENES, "val": VAL_SCENES, "test": TEST_SCENES}
OOD_MIN_PIXELS = 100  # an image with at least this many OOD pixels counts as OOD


@dataclass
class Sample:
    """One frame: ``image`` (3, H, W) float32 in [0, 1], ``label`` (H, W) int64 RUGD ids."""

    name: str
    scene: str
    image: torch.Tensor
    label: np.ndarray


def write_colormap(path: str | Path) -> Path:
    """Write RUGD's colormap file (``id name R G B`` per line) to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [f"{i} {name} {r} {g} {b}" for i, (name, (r, g, b)) in enumerate(zip(RUGD_CLASSES, RUGD_PALETTE))]
    path.write_text("\n".join(lines) + "\n")
    return path


def read_colormap(path: str | Path) -> tuple[tuple[str, ...], np.ndarray]:
    """Read a colormap file -> (class names in id order, (N, 3) uint8 palette)."""
    path = Path(path)
    if not path.is_file():
        raise AnomsynthError(f"no colormap file at {path}")
    entries = {}
    for number, line in enumerate(path.read_text().splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        try:
            index, name, rgb = int(parts[0]), " ".join(parts[1:-3]), [int(v) for v in parts[-3:]]
        except (ValueError, IndexError):
            raise AnomsynthError(f"{path} line {number} is not 'id name R G B': {line!r}") from None
        if len(parts) < 5 or not all(0 <= v <= 255 for v in rgb):
            raise AnomsynthError(f"{path} line {number} is not 'id name R G B': {line!r}")
        entries[index] = (name, rgb)
    if sorted(entries) != list(range(len(entries))):
        raise AnomsynthError(f"{path}: class ids must run 0..N-1 without gaps")
    names = tuple(entries[i][0] for i in range(len(entries)))
    palette = np.array([entries[i][1] for i in range(len(entries))], np.uint8)
    return names, palette


def is_ood_image(label: np.ndarray, min_pixels: int = OOD_MIN_PIXELS, include_water: bool = False) -> bool:
    """True when ``label`` (H, W) has at least ``min_pixels`` pixels of OOD classes."""
    return int(ood_mask(label, include_water).sum()) >= min_pixels


def load_annotation(path: str | Path, palette: np.ndarray = RUGD_PALETTE) -> np.ndarray:
    """Colour annotation PNG -> (H, W) int64 class ids."""
    path = Path(path)
    if not path.is_file():
        raise AnomsynthError(f"no such annotation file: {path}")
    try:
        with Image.open(path) as image:
            rgb = np.asarray(image.convert("RGB"))
    except OSError as error:
        raise AnomsynthError(f"{path} is not a readable image ({error})") from None
    try:
        return colors_to_labels(rgb, palette)
    except AnomsynthError as error:
        raise AnomsynthError(f"{path}: {error}") from None


class RUGDDataset:
    """Frames and labels of the given scenes (all scenes found when ``scenes`` is None).

    ``dataset[i]`` -> :class:`Sample`. Raises AnomsynthError for a root not in RUGD's layout, a
    missing scene, or a frame without its annotation.
    """

    def __init__(self, root: str | Path, scenes: list[str] | tuple[str, ...] | None = None):
        self.root = Path(root)
        frames, annotations = self.root / FRAMES_DIR, self.root / ANNOTATIONS_DIR
        for folder in (frames, annotations):
            if not folder.is_dir():
                raise AnomsynthError(f"{self.root} is not in RUGD's layout: missing folder {folder.name}/")
        colormap = annotations / COLORMAP_FILE
        if colormap.is_file():
            self.class_names, self.palette = read_colormap(colormap)
        else:
            self.class_names, self.palette = RUGD_CLASSES, RUGD_PALETTE
        available = sorted(p.name for p in frames.iterdir() if p.is_dir())
        if scenes is None:
            scenes = available
        missing = [s for s in scenes if s not in available]
        if missing:
            raise AnomsynthError(
                f"scene {missing[0]!r} not found under {frames} (found: {', '.join(available) or 'none'})"
            )
        self.scenes = list(scenes)
        self.items: list[tuple[str, Path, Path]] = []
        for scene in self.scenes:
            for frame in sorted((frames / scene).iterdir()):
                if frame.suffix.lower() not in IMAGE_SUFFIXES:
                    continue
                annotation = annotations / scene / (frame.stem + ".png")
                if not annotation.is_file():
                    raise AnomsynthError(f"frame {frame} has no annotation (expected {annotation})")
                self.items.append((scene, frame, annotation))

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> Sample:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        scene, frame, annotation = self.items[index]
        image = load_image(frame)
        label = load_annotation(annotation, self.palette)
        if tuple(label.shape) != tuple(image.shape[1:]):
            raise AnomsynthError(
                f"{annotation} is {label.shape[1]}x{label.shape[0]} but its frame is "
                f"{image.shape[2]}x{image.shape[1]}"
            )
        return Sample(name=frame.stem, scene=scene, image=image, label=label)

    def names(self) -> list[str]:
        """Frame names (file stems) in dataset order."""
        return [frame.stem for _, frame, _ in self.items]


def split_scenes(split: str) -> tuple[str, ...]:
    """The authors' scene list for ``split`` in {'train', 'val', 'test'}."""
    if split not in SPLITS:
        raise AnomsynthError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
    return SPLITS[split]


WORLD_TRAIN_SCENE = "world-train"


def training_frames(root: str | Path, include_water: bool = False) -> list[Path]:
    """In-distribution training frames of a dataset in RUGD's layout, as the authors choose them.

    The world's ``world-train`` scene when present, else RUGD's training scenes that exist under
    ``root``; frames with at least OOD_MIN_PIXELS OOD pixels are left out (annotations are read).
    """
    dataset_root = Path(root)
    frames_dir = dataset_root / FRAMES_DIR
    available = {p.name for p in frames_dir.iterdir() if p.is_dir()} if frames_dir.is_dir() else set()
    if WORLD_TRAIN_SCENE in available:
        scenes = [WORLD_TRAIN_SCENE]
    else:
        scenes = [s for s in TRAIN_SCENES if s in available]
    if not scenes:
        raise AnomsynthError(f"{dataset_root} has none of the training scenes ({WORLD_TRAIN_SCENE} or RUGD's)")
    dataset = RUGDDataset(dataset_root, scenes)
    keep = []
    for scene, frame, annotation in dataset.items:
        label = load_annotation(annotation, dataset.palette)
        if not is_ood_image(label, include_water=include_water):
            keep.append(frame)
    return keep
