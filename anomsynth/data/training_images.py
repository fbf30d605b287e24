"""The training images: which files of a folder are in-distribution, loaded small at the model's
size (the diffusion model's training loop, :mod:`anomsynth.diffusion.train`, reads them from here)."""

from __future__ import annotations

from pathlib import Path

import torch
from tqdm.auto import tqdm

from anomsynth.data.rugd import training_frames
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import load_image, resize

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


def find_images(root: str | Path) -> list[Path]:
    """In-distribution training images under ``root``.

    A dataset in RUGD's layout (``RUGD_frames-with-annotations/``) contributes its training
    scenes' frames without OOD pixels (see :func:`anomsynth.data.rugd.training_frames`); any other
    folder contributes every image file below it.
    """
    root = Path(root)
    if not root.is_dir():
        raise AnomsynthError(f"no such data folder: {root}")
    if (root / "RUGD_frames-with-annotations").is_dir():
        files = training_frames(root)
    else:
        files = sorted(p for p in root.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    if not files:
        raise AnomsynthError(f"no training images found under {root}")
    return files


def load_training_images(files: list[Path], size: tuple[int, int], progress: bool = True) -> torch.Tensor:
    """Images resized to ``size`` -> (N, 3, H, W) uint8 (kept small in memory)."""
    images = torch.empty((len(files), 3, *size), dtype=torch.uint8)
    for k, path in enumerate(tqdm(files, desc="loading images", disable=not progress, leave=False)):
        images[k] = resize(load_image(path), size).mul(255).round().to(torch.uint8)
    return images


__all__ = ["IMAGE_SUFFIXES", "find_images", "load_training_images"]
