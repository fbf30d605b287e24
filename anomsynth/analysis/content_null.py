"""The in-distribution change to expect at a pixel, given what the input shows there.

The model does not repaint all in-distribution content alike: the borders between classes, fine
textures and some colours change more than flat grass between any image and its edit. A global
null (one median for the whole image, :mod:`anomsynth.analysis.fusion`) counts those ordinary
changes as anomalous. The *content null* predicts, per feature space, the raw score that an
in-distribution pixel looking like this one gets: the mean score of its ``k`` nearest stored null
pixels (pixels of in-distribution images and their edits) in a standardised descriptor space of
the input's local content. Calibration then subtracts that expectation instead of the median.

Descriptor (15 numbers per pixel, of the input at the resolution the spaces compare at): CIELAB
/ 100 at three scales (Gaussian 0.7, 2 and 4 px), the three texture channels of
:func:`~anomsynth.analysis.image_spaces.texture_channels`, the local colour contrast |Lab − Lab at
4 px|, and the position (row / height, column / width). A nearest-neighbour mean extrapolates as a
constant: content unlike any in-distribution pixel gets the expectation of the nearest one, never
a made-up larger one that would hide it.

With ``null="content-spread"`` (an option, not the default: worse on validation,
docs/experiments/analysis-defaults.md) the
neighbours' score spread also scales the null's scale at each pixel.

Stored as safetensors (the null pixels' descriptors and scores; no pickle), beside the calibration
JSON that names it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from scipy import ndimage

from anomsynth.analysis.image_spaces import lab_channels, texture_channels
from anomsynth.errors import AnomsynthError

DESCRIPTOR_SIZE = 15
FORMAT = "anomsynth-content-null/1"
_LOADED: dict[tuple, ContentNull] = {}  # (resolved path, mtime, size) -> the loaded content null


def content_descriptor(image: torch.Tensor) -> np.ndarray:
    """``(3, h, w)`` RGB in [0, 1] -> ``(h * w, 15)`` float32 descriptors, row-major pixels."""
    lab = lab_channels(image[None])[0].numpy().astype(np.float64)  # (3, h, w)
    h, w = lab.shape[1:]
    fine = ndimage.gaussian_filter(lab, (0, 0.7, 0.7))
    mid = ndimage.gaussian_filter(lab, (0, 2, 2))
    coarse = ndimage.gaussian_filter(lab, (0, 4, 4))
    contrast = np.sqrt(((fine - coarse) ** 2).sum(0))[None]
    rows, cols = np.mgrid[0:h, 0:w]
    parts = [fine, texture_channels(lab[0]), (rows / h)[None], (cols / w)[None], mid, coarse, contrast]
    return np.concatenate([p.reshape(p.shape[0], -1) for p in parts]).T.astype(np.float32)


@dataclass(eq=False)
class ContentNull:
    """Null pixels: ``descriptors (N, 15)`` of in-distribution inputs and their raw ``scores (N, S)``
    in each of ``spaces``; :meth:`expected` is the mean score of the ``neighbours`` nearest."""

    spaces: tuple[str, ...]
    descriptors: np.ndarray
    scores: np.ndarray
    neighbours: int = 16
    _index: object = field(default=None, repr=False, compare=False)
    _typical: np.ndarray | None = field(default=None, repr=False, compare=False)

    def __post_init__(self):
        self.spaces = tuple(self.spaces)
        self.descriptors = np.asarray(self.descriptors, np.float32)
        self.scores = np.asarray(self.scores, np.float32)
        n = len(self.descriptors)
        if self.descriptors.ndim != 2 or self.descriptors.shape[1] != DESCRIPTOR_SIZE:
            raise AnomsynthError(
                f"content null descriptors must be (N, {DESCRIPTOR_SIZE}), got {self.descriptors.shape}"
            )
        if self.scores.shape != (n, len(self.spaces)):
            raise AnomsynthError(f"content null scores must be ({n}, {len(self.spaces)}), got {self.scores.shape}")
        if not 1 <= self.neighbours <= n:
            raise AnomsynthError(f"content null needs 1 <= neighbours <= {n} stored pixels, got {self.neighbours}")
        if not (np.isfinite(self.descriptors).all() and np.isfinite(self.scores).all()):
            raise AnomsynthError("content null holds non-finite values")

    def _neighbours(self):
        """The nearest-neighbour index over the standardised stored descriptors (built once)."""
        if self._index is None:
            from sklearn.neighbors import NearestNeighbors

            self._mean = self.descriptors.mean(0)
            self._std = self.descriptors.std(0) + 1e-6
            self._index = NearestNeighbors(n_neighbors=self.neighbours).fit((self.descriptors - self._mean) / self._std)
        return self._index

    def _neighbour_scores(self, descriptors: np.ndarray) -> np.ndarray:
        """``(P, 15)`` descriptors -> the stored scores of each one's ``neighbours`` nearest, ``(P, k, S)``."""
        index = self._neighbours()
        _, nearest = index.kneighbors((descriptors - self._mean) / self._std)
        return self.scores[nearest]

    def expected(self, image: torch.Tensor) -> dict[str, np.ndarray]:
        """``(3, h, w)`` input (at the compared resolution) -> the expected raw score per space, ``(h, w)``."""
        return self.expected_and_spread(image, spread=False)[0]

    def expected_and_spread(self, image: torch.Tensor, spread: bool = True
                            ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """``(3, h, w)`` input -> per space the expected raw score ``(h, w)`` and (``spread``) the
        *relative spread*: the standard deviation of the neighbours' scores over its mean across
        the stored pixels (1 = as variable as in-distribution content usually is), ``(h, w)``."""
        h, w = image.shape[-2:]
        near = self._neighbour_scores(content_descriptor(image))  # (h*w, k, S)
        expected = near.mean(1).reshape(h, w, -1)
        spreads = {}
        if spread:
            relative = (near.std(1) / self.typical_spread()).reshape(h, w, -1)
            spreads = {space: relative[..., j].astype(np.float32) for j, space in enumerate(self.spaces)}
        return {space: expected[..., j].astype(np.float32) for j, space in enumerate(self.spaces)}, spreads

    def typical_spread(self) -> np.ndarray:
        """``(S,)``: the mean over stored pixels (every 10th) of their neighbours' score standard
        deviation, per space (the stored pixel itself among its neighbours)."""
        if self._typical is None:
            near = self._neighbour_scores(self.descriptors[::10])
            self._typical = np.maximum(near.std(1).mean(0), 1e-12)
        return self._typical

    @classmethod
    def fit(cls, images: list[torch.Tensor], raw_maps: dict[str, list[np.ndarray]], pixels: int = 30000,
            neighbours: int = 16, seed: int = 0) -> ContentNull:
        """In-distribution inputs ``[(3, h, w), ...]`` and each space's raw maps of them ``[(h, w), ...]``
        (the same sizes) -> a content null keeping ``pixels`` randomly chosen null pixels."""
        if not images:
            raise AnomsynthError("a content null needs at least one in-distribution image")
        spaces = tuple(raw_maps)
        for space, maps in raw_maps.items():
            if len(maps) != len(images):
                raise AnomsynthError(f"{len(maps)} {space} maps for {len(images)} images")
            for image, m in zip(images, maps):
                if tuple(np.shape(m)) != tuple(image.shape[-2:]):
                    raise AnomsynthError(f"a {space} map is {np.shape(m)} but its image {tuple(image.shape[-2:])}")
        descriptors = np.concatenate([content_descriptor(image) for image in images])
        scores = np.stack([np.concatenate([np.ravel(m) for m in raw_maps[s]]) for s in spaces], 1)
        keep = np.random.default_rng(seed).permutation(len(descriptors))[:pixels]
        return cls(spaces, descriptors[keep], scores[keep], min(neighbours, len(keep)))

    def save(self, path: str | Path) -> Path:
        from safetensors.numpy import save_file

        path = Path(path)
        meta = {"format": FORMAT, "spaces": json.dumps(list(self.spaces)), "neighbours": str(self.neighbours)}
        save_file({"descriptors": self.descriptors, "scores": self.scores}, str(path), metadata=meta)
        return path

    @classmethod
    def load(cls, path: str | Path) -> ContentNull:
        """Read a saved content null; the same unchanged file gives the same object (its
        nearest-neighbour index is built once per process, not once per detector)."""
        path = Path(path)
        if not path.is_file():
            raise AnomsynthError(f"no content null file {path}")
        stat = path.stat()
        key = (str(path.resolve()), stat.st_mtime_ns, stat.st_size)
        if key not in _LOADED:
            _LOADED[key] = cls._read(path)
        return _LOADED[key]

    @classmethod
    def _read(cls, path: Path) -> ContentNull:
        from safetensors import SafetensorError, safe_open

        try:
            with safe_open(str(path), framework="numpy") as f:
                meta = f.metadata() or {}
                arrays = {name: f.get_tensor(name) for name in ("descriptors", "scores")}
            if meta.get("format") != FORMAT:
                raise AnomsynthError(f"{path} is not an anomsynth content null (format {meta.get('format')!r})")
            spaces, neighbours = tuple(json.loads(meta["spaces"])), int(meta["neighbours"])
        except AnomsynthError:
            raise
        except (SafetensorError, KeyError, ValueError, OSError) as error:
            raise AnomsynthError(f"{path} is not a readable content null ({error})") from None
        return cls(spaces, arrays["descriptors"], arrays["scores"], neighbours)
