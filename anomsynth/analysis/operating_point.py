"""An operating point fixed beforehand from in-distribution images only.

F1* and the best pixel F1 pick their threshold on the test labels; a robot, or anyone running
``detect`` on a new image, has none. :class:`OperatingPoint` holds the distribution of the final
anomaly-map scores (what ``Detection.anomaly`` holds) over the pixels of the ID images a model was
calibrated on: the score above which 1 % (5 %) of those pixels lie -- the threshold at a pixel
false-positive rate of 1 % (5 %) on ID data -- and 1001 evenly spaced quantiles from which any
other rate, or the rate of any threshold, is read. Stored under ``"operating_point"`` in a
model's ``calibration.json`` (:mod:`anomsynth.analysis.fusion`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from anomsynth.errors import AnomsynthError

FPRS = (0.01, 0.05)  # the pixel false-positive rates whose thresholds are stored exactly
DEFAULT_FPR = 0.01  # the rate ``detect``'s mask and the app's threshold start at
N_QUANTILES = 1001  # quantiles at levels 0, 0.001, ..., 1


def _key(fpr: float) -> str:
    return f"{fpr:g}"


@dataclass(frozen=True)
class OperatingPoint:
    """ID pixel scores summarised: ``thresholds`` (``"0.01"`` -> score at pixel FPR 1 %, ...),
    ``score_quantiles`` (1001 evenly spaced quantiles, levels 0 .. 1), over ``pixels`` pixels of
    ``id_images`` images; ``source``: what the maps were made with (``"data"``, ``"edit"``: the
    edit settings as ``dataclasses.asdict(EditConfig)``), {} where not recorded."""

    id_images: int
    pixels: int
    thresholds: dict[str, float]
    score_quantiles: tuple[float, ...]
    source: dict = field(default_factory=dict, compare=False)

    @classmethod
    def from_maps(cls, maps: list[np.ndarray]) -> OperatingPoint:
        """Final anomaly maps ``[(H, W), ...]`` of ID images (any sizes) -> their operating point.
        The threshold at rate f is the ``1 - f`` quantile of all their pixels (linear interpolation);
        ``source["image_size"]`` ``[H, W]`` where all maps have one size."""
        if not maps:
            raise AnomsynthError("an operating point needs the maps of at least one in-distribution image")
        values = np.concatenate([np.asarray(m, dtype=np.float64).ravel() for m in maps])
        if values.size == 0 or not np.isfinite(values).all():
            raise AnomsynthError("an operating point needs finite scores of at least one pixel")
        levels = np.linspace(0.0, 1.0, N_QUANTILES)
        shapes = {np.shape(m) for m in maps}
        size = {"image_size": list(shapes.pop())} if len(shapes) == 1 and len(next(iter(shapes))) == 2 else {}
        return cls(len(maps), int(values.size), {_key(f): float(np.quantile(values, 1.0 - f)) for f in FPRS},
                   tuple(float(q) for q in np.quantile(values, levels)), size)

    def threshold_at(self, fpr: float) -> float:
        """The map score above which a fraction ``fpr`` (in [0, 1]) of the ID pixels lie: the
        stored value for 0.01 and 0.05, else interpolated between the quantiles."""
        fpr = float(fpr)
        if not 0.0 <= fpr <= 1.0:
            raise AnomsynthError(f"a false-positive rate is between 0 and 1, got {fpr:g}")
        for key, value in self.thresholds.items():
            if abs(float(key) - fpr) < 1e-12:
                return float(value)
        quantiles = np.asarray(self.score_quantiles)
        return float(np.interp(1.0 - fpr, np.linspace(0.0, 1.0, len(quantiles)), quantiles))

    def fpr_at(self, threshold: float) -> float:
        """The fraction of ID pixels scoring above ``threshold``, read from the quantiles (linear
        between neighbouring quantiles; at a run of equal quantiles, the pixels equal to it count
        as not above): 1 below the lowest score, 0 at or above the highest."""
        quantiles = np.asarray(self.score_quantiles)
        levels = np.linspace(0.0, 1.0, len(quantiles))
        t = float(threshold)
        if t < quantiles[0]:
            return 1.0
        if t >= quantiles[-1]:
            return 0.0
        i = int(np.searchsorted(quantiles, t, side="right"))  # quantiles[i - 1] <= t < quantiles[i]
        lo, hi = quantiles[i - 1], quantiles[i]
        below = levels[i - 1] + (t - lo) / (hi - lo) * (levels[i] - levels[i - 1])
        return float(min(1.0, max(0.0, 1.0 - below)))

    def to_json(self) -> dict:
        return {"id_images": self.id_images, "pixels": self.pixels, "thresholds": dict(self.thresholds),
                "score_quantiles": list(self.score_quantiles), **({"source": self.source} if self.source else {})}

    @classmethod
    def from_json(cls, payload: dict) -> OperatingPoint:
        try:
            quantiles = tuple(float(q) for q in payload["score_quantiles"])
            point = cls(int(payload["id_images"]), int(payload["pixels"]),
                        {str(k): float(v) for k, v in payload["thresholds"].items()}, quantiles,
                        dict(payload.get("source") or {}))
        except (KeyError, TypeError, ValueError, AttributeError):
            raise AnomsynthError("the calibration's operating point is malformed") from None
        if len(quantiles) < 2 or np.any(np.diff(quantiles) < 0):
            raise AnomsynthError("the calibration's operating point needs increasing score quantiles")
        return point


EDIT_KEYS = ("guidance", "strength", "sampler", "steps", "t_start", "eta", "evaluate_at", "samples",
             "robust_scale")  # the edit settings that shape the maps' scores (not the seed)


def measured_edit(point: OperatingPoint, calibration_file: str | Path | None) -> dict:
    """The edit settings ``point``'s maps were made with: its own record, else those of the
    calibration file it lies in (``source.edit``: the null's settings, which ``calibrate`` also
    measures the point with); {} where neither says."""
    if point.source.get("edit"):
        return dict(point.source["edit"])
    try:
        return dict(json.loads(Path(calibration_file).read_text()).get("source", {}).get("edit") or {})
    except (OSError, TypeError, ValueError, AttributeError):
        return {}


def settings_differ(measured: dict, used: dict) -> list[str]:
    """The edit settings (``dataclasses.asdict(EditConfig)`` dicts) in which a run ``used`` others
    than the operating point was ``measured`` with, as ``"samples 1 (measured: 6)"``; [] where
    they agree or nothing was recorded."""
    if not measured:
        return []
    return [f"{key} {used.get(key)} (measured: {measured.get(key)})" for key in EDIT_KEYS
            if key in measured and measured.get(key) != used.get(key)]


def size_differs(point: OperatingPoint, size: tuple[int, int]) -> list[str]:
    """``["size 320x256 (measured: 80x64)"]`` where an input of ``size`` (H, W) is not the size of
    the images the point was measured on (larger inputs' ID scores spread wider); [] where it is,
    or the point does not say."""
    measured = point.source.get("image_size")
    if not measured or list(size) == list(measured):
        return []
    return [f"size {size[1]}x{size[0]} (measured: {measured[1]}x{measured[0]})"]


def format_fpr(fpr: float) -> str:
    """A rate as the app and ``detect`` print it: ``1.0 %``, ``0.05 %``, ``0 %``."""
    percent = 100.0 * fpr
    if fpr <= 0.0:
        return "0 %"
    return f"{percent:.1f} %" if percent >= 0.95 else f"{percent:.2g} %"
