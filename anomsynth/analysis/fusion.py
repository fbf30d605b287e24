"""Several feature spaces in one anomaly score, each calibrated against its own null distribution.

Distances in different spaces have different scales (Delta E / 100, log texture energies, 1 - cos
of U-Net features). Each space's raw map is calibrated by its *null*: the distribution of that
space's raw scores between in-distribution images and their edits (nothing to find there), as
``z = (raw - median) / (q99 - median)``: 0 is a typical in-distribution change, 1 the top 1% of
them. With a *content null* (:mod:`anomsynth.analysis.content_null`) the median is replaced at
each pixel by the score expected of in-distribution content that looks like the input there:
``z = (raw - expected) / (q99 - median)``. The fused score is a combination of the calibrated maps
(``mean`` by default; ``max``).
Without a calibration file each map is calibrated by its own image (median and 99th percentile
over the image's pixels), which ranks pixels within an image but not across images.

A calibration is stored as JSON beside a model (``calibration.json`` in its folder, see
:func:`calibration_path`) or anywhere (``--calibration FILE``); its content null, if any, in a
safetensors file beside it that the JSON names; its operating point (the final maps' scores on the
ID images, :mod:`anomsynth.analysis.operating_point`) under ``"operating_point"``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from anomsynth.analysis.content_null import ContentNull
from anomsynth.analysis.operating_point import OperatingPoint
from anomsynth.errors import AnomsynthError

FUSION_RULES = ("mean", "max")
CALIBRATION_FILE = "calibration.json"


@dataclass(frozen=True)
class NullStats:
    """A space's null: the median and 99th percentile of its raw scores on in-distribution pairs."""

    median: float
    q99: float

    @property
    def scale(self) -> float:
        return max(self.q99 - self.median, 1e-12)


def null_stats(raw_maps: list[np.ndarray]) -> NullStats:
    """Raw score maps ``[(H, W), ...]`` of in-distribution pairs -> their :class:`NullStats`."""
    values = np.concatenate([np.asarray(m, dtype=np.float64).ravel() for m in raw_maps])
    if values.size == 0 or not np.isfinite(values).all():
        raise AnomsynthError("a null distribution needs finite scores of at least one image")
    return NullStats(float(np.median(values)), float(np.quantile(values, 0.99)))


SPREAD_FLOOR = 0.25  # a relative spread below this counts as this (few neighbours, all alike)


def calibrate(raw: np.ndarray, stats: NullStats | None, expected: np.ndarray | None = None,
              spread: np.ndarray | None = None) -> np.ndarray:
    """``(H, W)`` raw map -> calibrated map; ``stats=None`` calibrates by the map's own pixels;
    ``expected`` ``(H, W)``, the content null's expected score, replaces the median; ``spread``
    ``(H, W)``, its relative spread (1 = typical), scales the null's scale at each pixel."""
    raw = np.asarray(raw, dtype=np.float32)
    stats = stats or null_stats([raw])
    center = stats.median if expected is None else np.asarray(expected, dtype=np.float32)
    scale = stats.scale if spread is None else stats.scale * np.maximum(np.asarray(spread, np.float32), SPREAD_FLOOR)
    return ((raw - center) / scale).astype(np.float32)


def fuse(calibrated: list[np.ndarray], rule: str = "mean") -> np.ndarray:
    """Calibrated maps ``[(H, W), ...]`` -> one ``(H, W)`` float32 map."""
    if rule not in FUSION_RULES:
        raise AnomsynthError(f"unknown fusion rule {rule!r}; choose one of {', '.join(FUSION_RULES)}")
    if not calibrated:
        raise AnomsynthError("fusion needs at least one feature space")
    stack = np.stack(calibrated).astype(np.float32)
    return stack.mean(0) if rule == "mean" else stack.max(0)


@dataclass
class Calibration:
    """Null statistics per feature space, and what they were measured on."""

    spaces: dict[str, NullStats]
    source: dict = field(default_factory=dict)  # data, number of images, edit settings
    content: ContentNull | None = None  # the expected score given the input's content, if measured
    operating_point: OperatingPoint | None = None  # the final maps' scores on the ID images (None: not measured)

    def stats(self, space: str) -> NullStats | None:
        return self.spaces.get(space)

    def save(self, path: str | Path) -> Path:
        """Write the JSON at ``path`` (and the content null beside it, ``<stem>-content.safetensors``)."""
        path = Path(path)
        payload = {"format": "anomsynth-calibration/1", "source": self.source,
                   "spaces": {k: asdict(v) for k, v in self.spaces.items()}}
        if self.content is not None:
            content_file = path.with_name(f"{path.stem}-content.safetensors")
            self.content.save(content_file)
            payload["content_null"] = content_file.name
        if self.operating_point is not None:
            payload["operating_point"] = self.operating_point.to_json()
        path.write_text(json.dumps(payload, indent=1))
        return path

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        path = Path(path)
        try:
            payload = json.loads(path.read_text())
            spaces = {k: NullStats(float(v["median"]), float(v["q99"])) for k, v in payload["spaces"].items()}
        except FileNotFoundError:
            raise AnomsynthError(f"no calibration file {path}") from None
        except (ValueError, KeyError, TypeError, AttributeError):
            raise AnomsynthError(f"{path} is not an anomsynth calibration file") from None
        content_file = payload.get("content_null")
        content = ContentNull.load(path.with_name(Path(str(content_file)).name)) if content_file else None
        point = payload.get("operating_point")
        point = None if point is None else OperatingPoint.from_json(point)
        return cls(spaces, payload.get("source", {}), content, point)


def save_operating_point(path: str | Path, point: OperatingPoint) -> Path:
    """Add (or replace) the ``"operating_point"`` of the calibration file at ``path``; every other
    field and the content null file stay as they are."""
    path = Path(path)
    Calibration.load(path)  # a clear error for a missing or foreign file
    payload = json.loads(path.read_text())
    payload["operating_point"] = point.to_json()
    path.write_text(json.dumps(payload, indent=1))
    return path


def calibration_path(model_spec: str | Path) -> Path | None:
    """The calibration file beside a model folder (``default`` = the built-in model), if any."""
    from anomsynth.diffusion.loaders import DEFAULT_MODEL_DIR

    folder = DEFAULT_MODEL_DIR if str(model_spec) == "default" else Path(model_spec)
    path = folder / CALIBRATION_FILE
    return path if path.is_file() else None
