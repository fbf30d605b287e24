"""Reader of the procedural world dataset (RUGD layout) with its clean twins and manifest.

Layout under ``root`` (written by ``python -m anomsynth world``)::

    RUGD_frames-with-annotations/<scene>/<name>.png      scenes world-train/-val/-test (ID), world-ood
    RUGD_annotations/<scene>/<name>.png                  colour labels (RUGD palette)
    RUGD_clean-twins/world-ood/<name>.png                the OOD frame with its anomalies left out
    RUGD_clean-twins/world-ood/annotations/<name>.png    the twin's label
    world.json                                           manifest (sizes, seeds, objects per frame)
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from anomsynth.data.rugd import RUGDDataset, Sample, load_annotation
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import load_image

CLEAN_TWINS_DIR = "RUGD_clean-twins"
MANIFEST = "world.json"
TRAIN_SCENE, VAL_SCENE, TEST_SCENE, OOD_SCENE = "world-train", "world-val", "world-test", "world-ood"
SUBSETS = {"ood": (OOD_SCENE,), "all": (TEST_SCENE, OOD_SCENE), "id": (TEST_SCENE,),
           "train": (TRAIN_SCENE,), "val": (VAL_SCENE,)}


@dataclass
class CleanTwin:
    """The clean twin of an OOD frame: ``image`` (3, H, W) in [0, 1], ``label`` (H, W) int64."""

    name: str
    image: torch.Tensor
    label: np.ndarray


class WorldDataset(RUGDDataset):
    """A world dataset's frames of one subset: ``ood`` (world-ood), ``id`` (world-test),
    ``all`` (both), ``train``, ``val``. ``dataset[i]`` -> :class:`Sample`; :meth:`clean_twin`
    gives an OOD frame's twin; :attr:`manifest` the parsed ``world.json`` (None if absent)."""

    def __init__(self, root: str | Path, subset: str = "ood"):
        if subset not in SUBSETS:
            raise AnomsynthError(f"unknown world subset {subset!r}; choose one of {', '.join(SUBSETS)}")
        super().__init__(root, list(SUBSETS[subset]))
        self.subset = subset
        manifest = self.root / MANIFEST
        self.manifest = json.loads(manifest.read_text()) if manifest.is_file() else None

    def twin_paths(self, name: str) -> tuple[Path, Path]:
        stem = Path(name).stem
        folder = self.root / CLEAN_TWINS_DIR / OOD_SCENE
        return folder / f"{stem}.png", folder / "annotations" / f"{stem}.png"

    def has_twin(self, name: str) -> bool:
        return all(p.is_file() for p in self.twin_paths(name))

    def clean_twin(self, name: str) -> CleanTwin:
        """The clean twin of OOD frame ``name`` (file stem); AnomsynthError if there is none."""
        image_path, label_path = self.twin_paths(name)
        if not image_path.is_file():
            raise AnomsynthError(f"no clean twin for {name!r} (expected {image_path})")
        return CleanTwin(Path(name).stem, load_image(image_path), load_annotation(label_path, self.palette))

    def objects(self, name: str) -> list[dict]:
        """The manifest's anomaly objects of frame ``name`` (empty without a manifest)."""
        if not self.manifest:
            return []
        file = Path(name).stem + ".png"
        for record in self.manifest.get("images", []):
            if record["file"] == file:
                return record.get("objects", [])
        return []


def is_world(root: str | Path) -> bool:
    """True when ``root`` looks like a world dataset (manifest or a world-train/world-ood scene)."""
    root = Path(root)
    frames = root / "RUGD_frames-with-annotations"
    return (root / MANIFEST).is_file() or (frames / TRAIN_SCENE).is_dir() or (frames / OOD_SCENE).is_dir()


__all__ = ["WorldDataset", "CleanTwin", "Sample", "is_world", "SUBSETS"]
