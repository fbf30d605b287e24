"""Several feature spaces in one anomaly score, each calibrated against its own null distribution.

Distances in different spaces have different scales (Delta E / 100, log texture energies, 1 - cos
of U-Net features). Each space's raw map is calibrated by its *null*: the distribution of that
space's raw scores between in-distribution images and their edits (nothing to find there), as
``z = (raw - median) / (q99 - median)``: 0 is a typical in-distribution change, 1 the top 1% of
them. The fused score is a combination of the calibrated maps (``mean`` by default; ``max``).
Without a calibration file each map is calibrated by its own image (median and 99th percentile
over the image's pixels), which ranks pixels within an image but not across images.

A calibration is stored as JSON beside a model (``calibration.json`` in its folder, see
:func:`calibration_path`) or anywhere (``--calibration FILE``).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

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


def calibrate(raw: np.ndarray, stats: NullStats | None) -> np.ndarray:
    """``(H, W)`` raw map -> calibrated map; ``stats=None`` calibrates by the map's own pixels."""
    raw = np.asarray(raw, dtype=np.float32)
    stats = stats or null_stats([raw])
    return ((raw - stats.median) / stats.scale).astype(np.float32)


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

    def stats(self, space: str) -> NullStats | None:
        return self.spaces.get(space)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        payload = {"format": "anomsynth-calibration/1", "source": self.source,
                   "spaces": {k: asdict(v) for k, v in self.spaces.items()}}
        path.write_text(json.dumps(payload, indent=1))
        return path

    @classmethod
    def load(cls, path: str | Path) -> "Calibration":
        path = Path(path)
        try:
            payload = json.loads(path.read_text())
            spaces = {k: NullStats(float(v["median"]), float(v["q99"])) for k, v in payload["spaces"].items()}
        except FileNotFoundError:
            raise AnomsynthError(f"no calibration file {path}") from None
        except (ValueError, KeyError, TypeError):
            raise AnomsynthError(f"{path} is not an anomsynth calibration file") from None
        return cls(spaces, payload.get("source", {}))


def calibration_path(model_spec: str | Path) -> Path | None:
    """The calibration file beside a model folder (``default`` = the built-in model), if any."""
    from anomsynth.diffusion.models import DEFAULT_MODEL_DIR

    folder = DEFAULT_MODEL_DIR if str(model_spec) == "default" else Path(model_spec)
    path = folder / CALIBRATION_FILE
    return path if path.is_file() else None
