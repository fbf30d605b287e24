"""One interface over the evaluation datasets (world, RUGD, RELLIS-3D).

A :class:`Source` lists evaluation items (name, image file, label file) and ID training items,
loads ``(image (3, H, W) in [0, 1], label (H, W) int64)``, and knows its class table: which ids
are OOD and which are void. Items are plain tuples of strings so they travel to Ray workers.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from anomsynth.data import rellis as rellis_data
from anomsynth.data import rugd as rugd_data
from anomsynth.data import world as world_data
from anomsynth.data.classes import RELLIS_CLASSES, RELLIS_OOD_IDS, RUGD_CLASSES, ood_class_ids
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import load_image

DATASETS = ("world", "rugd", "rellis")
VOID_IDS = (0,)


@dataclass(frozen=True)
class Item:
    name: str
    image: str
    label: str


@dataclass
class Source:
    """``kind`` in DATASETS; ``subset``: ``ood`` (images with anomalies), ``all`` (with the ID
    test images) or ``id`` (world: the ID test images alone); ``split``: which scenes / list the
    evaluation images come from."""

    kind: str
    root: str
    subset: str = "ood"
    split: str | None = None
    include_water: bool = False
    _world: object = field(default=None, init=False, repr=False, compare=False)  # the twins' reader, once

    def __post_init__(self):
        if self.kind not in DATASETS:
            raise AnomsynthError(f"unknown dataset {self.kind!r}; choose one of {', '.join(DATASETS)}")
        if self.subset not in ("ood", "all", "id"):
            raise AnomsynthError(f"unknown subset {self.subset!r}; choose ood, all or id")
        if self.subset == "id" and self.kind != "world":
            raise AnomsynthError("subset id (the ID test images alone) is for world datasets; use all for "
                                 f"{self.kind}")
        if not Path(self.root).is_dir():
            raise AnomsynthError(f"dataset root {self.root} is not a folder")

    # class table ------------------------------------------------------------------------
    @property
    def class_names(self) -> dict[int, str]:
        if self.kind == "rellis":
            return dict(RELLIS_CLASSES)
        return dict(enumerate(RUGD_CLASSES))

    @property
    def ood_ids(self) -> tuple[int, ...]:
        return tuple(RELLIS_OOD_IDS) if self.kind == "rellis" else ood_class_ids(self.include_water)

    @property
    def void_ids(self) -> tuple[int, ...]:
        return VOID_IDS

    def ood_table(self) -> np.ndarray:
        table = np.zeros(256, bool)
        table[list(self.ood_ids)] = True
        return table

    def masks(self, label: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(ood, void)`` bool masks of a label."""
        label = np.asarray(label)
        return self.ood_table()[label], np.isin(label, self.void_ids)

    # items -------------------------------------------------------------------------------
    def _rugd_items(self, scenes) -> list[Item]:
        dataset = rugd_data.RUGDDataset(self.root, scenes)
        return [Item(frame.stem, str(frame), str(annotation)) for _, frame, annotation in dataset.items]

    def _is_ood(self, label: np.ndarray) -> bool:
        if self.kind == "rellis":
            return rellis_data.is_ood_image(label)
        return rugd_data.is_ood_image(label, include_water=self.include_water)

    def eval_items(self, progress: bool = False) -> list[Item]:
        """Evaluation items in a fixed order (labels are read to pick OOD images, except for the
        world, whose ``world-ood`` scene holds exactly its OOD images)."""
        if self.kind == "world":
            scenes = world_data.SUBSETS[self.subset]
            return self._rugd_items(list(scenes))
        if self.kind == "rugd":
            split = self.split or "all"
            frames = Path(self.root) / rugd_data.FRAMES_DIR
            available = sorted(p.name for p in frames.iterdir() if p.is_dir()) if frames.is_dir() else None
            scenes = (
                available if split == "all" else [s for s in rugd_data.split_scenes(split) if s in (available or [])]
            )
            candidates = self._rugd_items(scenes)
        else:
            dataset = rellis_data.RellisDataset(self.root, self.split or "test")
            candidates = [Item(dataset.name(i), *(str(p) for p in dataset.paths(i))) for i in range(len(dataset))]
        if self.subset == "all":
            return candidates
        from tqdm.auto import tqdm

        return [item for item in tqdm(candidates, desc="finding OOD images", disable=not progress)
                if self._is_ood(self.load_label(item))]

    def train_items(self) -> list[Item]:
        """Candidate ID training items (OOD images among them are skipped by the callers that
        read labels; see :meth:`is_id_training_label`)."""
        if self.kind == "world":
            return self._rugd_items([world_data.TRAIN_SCENE])
        if self.kind == "rugd":
            frames = Path(self.root) / rugd_data.FRAMES_DIR
            available = {p.name for p in frames.iterdir() if p.is_dir()} if frames.is_dir() else set()
            scenes = [s for s in rugd_data.TRAIN_SCENES if s in available]
            if not scenes:
                raise AnomsynthError(f"{self.root} has none of RUGD's training scenes")
            return self._rugd_items(scenes)
        dataset = rellis_data.RellisDataset(self.root, "train")
        return [Item(dataset.name(i), *(str(p) for p in dataset.paths(i))) for i in range(len(dataset))]

    def is_id_training_label(self, label: np.ndarray) -> bool:
        return not self._is_ood(label)

    # loading -----------------------------------------------------------------------------
    def load_label(self, item: Item) -> np.ndarray:
        if self.kind == "rellis":
            return rellis_data.load_label(item.label)
        return rugd_data.load_annotation(item.label)

    def load(self, item: Item) -> tuple[torch.Tensor, np.ndarray]:
        image = load_image(item.image)
        label = self.load_label(item)
        if tuple(label.shape) != tuple(image.shape[1:]):
            raise AnomsynthError(f"{item.label} is {label.shape[1]}x{label.shape[0]} but its frame is "
                                 f"{image.shape[2]}x{image.shape[1]}")
        return image, label

    def clean_twin(self, item: Item) -> torch.Tensor:
        """The frame without its anomalies, ``(3, H, W)`` in [0, 1]: a perfect edit, which only the
        world's generator can give (``RUGD_clean-twins``; an in-distribution frame is its own
        twin); AnomsynthError for other datasets."""
        if self.kind != "world":
            raise AnomsynthError(f"the oracle needs clean twins, which only world datasets have (this is {self.kind})")
        if self._world is None:
            self._world = world_data.WorldDataset(self.root)
        if not self._world.has_twin(item.name) and not self.masks(self.load_label(item))[0].any():
            return load_image(item.image)
        return self._world.clean_twin(item.name).image


def evenly_spaced(items: list, n: int | None) -> list:
    """``n`` items spread evenly over the list (all of them when n is None or >= len)."""
    if n is None or n >= len(items):
        return list(items)
    if n <= 0:
        return []
    index = np.round(np.linspace(0, len(items) - 1, n)).astype(int)
    return [items[i] for i in index]


def class_pixel_counts(source: Source, max_frames: int | None = 2000, progress: bool = False) -> dict:
    """Per class id over (up to ``max_frames`` evenly spaced) ID training frames: ``counts`` =
    pixels of the class, ``image_counts`` = frames that contain it (the authors' "image frequency"
    is ``image_counts / frames``); ``frames`` = ID frames used."""
    from tqdm.auto import tqdm

    items = evenly_spaced(source.train_items(), max_frames)
    counts = np.zeros(256, np.int64)
    image_counts = np.zeros(256, np.int64)
    used = 0
    for item in tqdm(items, desc="class frequencies", disable=not progress):
        label = source.load_label(item)
        if not source.is_id_training_label(label):
            continue
        frame_counts = np.bincount(label.ravel(), minlength=256)[:256]
        counts += frame_counts
        image_counts += frame_counts > 0
        used += 1
    if used == 0:
        raise AnomsynthError("no in-distribution training frames to count class frequencies on")
    return {"frames": used, "counts": counts.tolist(), "image_counts": image_counts.tolist()}


__all__ = ["Source", "Item", "DATASETS", "evenly_spaced", "class_pixel_counts"]
