"""Pictures of results for the page: one colour scale for compared maps, colourbars, the
thresholded mask with its AP / F1 against ground truth, the comparison figure, the "download all" zip.

A :class:`Result` is what the page keeps of one run (small numpy arrays, no tensors).
"""

from __future__ import annotations

import io
import json
import textwrap
import zipfile
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
from PIL import Image

from anomsynth.analysis.operating_point import OperatingPoint, format_fpr
from anomsynth.pipeline import Detection
from anomsynth.viz import heatmap, mark, overlay, resize_nearest, segment_boundaries, side_by_side, to_uint8

CMAP = "inferno"
UNCERTAINTY_CMAP = "viridis"  # not the map's colours: a spread, not a score


@dataclass
class Result:
    """One run as the page keeps it. Images ``(H, W, 3)`` uint8 at the input's size unless noted."""

    label: str  # e.g. "reverse 1e+04"
    input: np.ndarray
    edited: np.ndarray
    edited_model: np.ndarray  # (h, w, 3) at the model's resolution
    anomaly: np.ndarray  # (H, W) float32
    rgb_difference: np.ndarray  # (H, W) float32
    segments: np.ndarray  # (H, W) uint8 picture with boundaries
    tsne: np.ndarray | None
    settings: dict
    command: str
    ground_truth: np.ndarray | None = None  # (H, W) bool
    timings: dict = field(default_factory=dict)
    composite: np.ndarray | None = None  # the input plus the upsampled change: what the page shows as "edited"
    uncertainty: np.ndarray | None = None  # (H, W) float32 std of the samples' maps (None: one sample)
    segment_levels: np.ndarray | None = None  # (L, H, W) int32 the segmentations the map is pooled over
    library_settings: dict = field(default_factory=dict)  # the settings in the library's units (command.txt's)
    domain: dict | None = None  # the domain check's report (DomainReport.to_dict()), where there is one
    operating_point: OperatingPoint | None = None  # the calibration's ID score distribution (None: not measured)
    id_rate_caveat: str = ""  # the edit settings the ID rate was not measured with ("" = measured with these)

    @property
    def shown_edit(self) -> np.ndarray:
        """The edit as the page shows it: the detail-preserving composite where there is one."""
        return self.composite if self.composite is not None else self.edited


def result_from_detection(detection: Detection, label: str, settings: dict, command: str,
                          ground_truth: np.ndarray | None = None, library_settings: dict | None = None,
                          operating_point: OperatingPoint | None = None) -> Result:
    """What the page keeps of a :class:`Detection` (``settings``: the page's values;
    ``operating_point``: the detector's, :attr:`Detector.operating_point`)."""
    a = detection.analysis
    image = to_uint8(detection.input)
    h, w = image.shape[:2]
    tsne = None
    if a.embedding_input is not None and a.embedding_edited is not None:
        tsne = side_by_side(resize_nearest(a.embedding_input, (h, w)), resize_nearest(a.embedding_edited, (h, w)),
                            gap=6)
    truth = ground_truth if ground_truth is not None and ground_truth.shape == (h, w) else None
    several = detection.sample_maps is not None and len(detection.sample_maps) > 1
    levels = None if a.segment_levels is None else np.asarray(a.segment_levels)
    if levels is not None:  # kept per session: the smallest type that holds the ids
        levels = levels.astype(np.int16 if levels.max(initial=0) < 2**15 else np.int32)
    domain = getattr(detection, "domain", None)
    return Result(label, image, to_uint8(a.edited_aligned), to_uint8(detection.edited_model),
                  a.anomaly.astype(np.float32), a.rgb_difference.astype(np.float32),
                  segment_boundaries(image, a.segment_ids), tsne, dict(settings), command, truth,
                  dict(detection.timings), None if detection.composite is None else to_uint8(detection.composite),
                  uncertainty=detection.uncertainty if several else None, segment_levels=levels,
                  library_settings=dict(library_settings or {}),
                  domain=domain.to_dict() if domain is not None and hasattr(domain, "to_dict") else None,
                  operating_point=operating_point)


def out_of_domain(result: Result) -> bool:
    """Whether the domain check called ``result``'s input outside the model's world."""
    return result.domain is not None and not result.domain.get("in_domain", True)


def marked(picture: np.ndarray | None, result: Result) -> np.ndarray | None:
    """``picture`` (a map of ``result``) with the out-of-domain mark burned in where the check
    called the input outside the model's world (:func:`anomsynth.viz.mark`); else as it is."""
    return mark(picture) if picture is not None and out_of_domain(result) else picture


def uncertainty_picture(values: np.ndarray) -> tuple[np.ndarray, tuple[float, float]]:
    """The samples' standard deviation ``(H, W)`` as a heatmap on its own scale (0 to its maximum)."""
    top = float(np.max(values)) if values.size else 0.0
    scale = (0.0, top if top > 0 else 1.0)
    return heatmap(values, vmin=scale[0], vmax=scale[1], cmap=UNCERTAINTY_CMAP), scale


def shared_scale(maps) -> tuple[float, float]:
    """One colour scale for several anomaly maps: from min(0, the lowest value) to the largest
    (calibrated fused scores go below 0 where a pixel changed less than ID content like it is expected to)."""
    maps = list(maps)
    top = max((float(np.max(m)) for m in maps), default=1.0)
    low = min([0.0] + [float(np.min(m)) for m in maps])
    return low, top if top > low else low + 1.0


def map_picture(values: np.ndarray, scale: tuple[float, float]) -> np.ndarray:
    return heatmap(values, vmin=scale[0], vmax=scale[1], cmap=CMAP)


def colourbar(scale: tuple[float, float], label: str, width_px: int = 420, cmap: str = CMAP) -> np.ndarray:
    """A horizontal matplotlib colourbar ``(h, w, 3)`` uint8 for ``scale = (vmin, vmax)``."""
    return _colourbar((round(float(scale[0]), 6), round(float(scale[1]), 6)), label, width_px, cmap).copy()


@lru_cache(maxsize=64)
def _colourbar(scale: tuple[float, float], label: str, width_px: int, cmap: str) -> np.ndarray:
    from matplotlib import colormaps
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    lines = textwrap.wrap(label, max(20, width_px // 6)) or [""]  # the title wraps instead of being cut
    below, bar, line = 0.26, 0.16, 0.14  # inches: tick labels, the bar, one title line (8 pt and its leading)
    height = below + bar + 0.06 + line * len(lines) + 0.04
    fig = Figure(figsize=(width_px / 100, height), dpi=100)
    ax = fig.add_axes((0.04, below / height, 0.92, bar / height))
    label = "\n".join(lines)
    from matplotlib.colorbar import ColorbarBase

    ColorbarBase(ax, cmap=colormaps[cmap], norm=Normalize(*scale), orientation="horizontal")
    ax.tick_params(labelsize=8, length=2, pad=1)
    ax.set_title(label, fontsize=8, pad=2)
    return figure_array(fig)


def figure_array(fig) -> np.ndarray:
    """A matplotlib Figure -> ``(h, w, 3)`` uint8 (Agg canvas)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def mask_picture(image: np.ndarray, mask: np.ndarray, truth: np.ndarray | None) -> np.ndarray:
    """The input, dimmed, with the thresholded mask in red and the ground truth's outline in green."""
    out = (image.astype(np.float32) * 0.55).astype(np.uint8)
    out[mask] = (0.35 * image[mask] + 0.65 * np.array([230, 40, 40])).astype(np.uint8)
    if truth is not None:
        edge = truth & ~(np.roll(truth, 1, 0) & np.roll(truth, -1, 0) & np.roll(truth, 1, 1) & np.roll(truth, -1, 1))
        out[edge] = (60, 230, 60)
    return out


def scores(anomaly: np.ndarray, truth: np.ndarray | None, threshold: float) -> dict[str, float] | None:
    """AP of the map (threshold-free) and F1 / precision / recall of ``anomaly >= threshold``."""
    if truth is None or not truth.any() or truth.all():
        return None
    from sklearn.metrics import average_precision_score

    predicted = anomaly >= threshold
    tp = float((predicted & truth).sum())
    precision = tp / max(float(predicted.sum()), 1.0)
    recall = tp / float(truth.sum())
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return {"ap": float(average_precision_score(truth.reshape(-1), anomaly.reshape(-1))), "f1": f1,
            "precision": precision, "recall": recall, "flagged": float(predicted.mean())}


def id_rate_text(point: OperatingPoint | None, threshold: float) -> str:
    """The threshold's false-positive rate on the ID calibration images, as the page writes it."""
    if point is None:
        return "no ID false-positive rate: the model's calibration has none (python -m anomsynth calibrate)"
    return f"{format_fpr(point.fpr_at(threshold))} of ID pixels above (the calibration images' false-positive rate)"


def scores_text(result: Result, threshold: float) -> str:
    s = scores(result.anomaly, result.ground_truth, threshold)
    flagged = float((result.anomaly >= threshold).mean())
    rate = id_rate_text(result.operating_point, threshold)
    if s is None:
        return (f"threshold {threshold:.3f}: **{rate}**; {100 * flagged:.1f}% of this image's pixels flagged "
                "(no ground truth for this image: pick an example to see AP and F1)")
    return (f"**AP {s['ap']:.3f}** (all thresholds) · at threshold {threshold:.3f} (**{rate}**): "
            f"**F1 {s['f1']:.3f}** (precision {s['precision']:.2f}, recall {s['recall']:.2f}), "
            f"{100 * flagged:.1f}% flagged")


def comparison_figure(results: list[Result], threshold: float) -> np.ndarray:
    """Columns = results; rows = edited, anomaly map on ONE shared colour scale, mask at threshold;
    a colourbar for the shared scale. Returns ``(h, w, 3)`` uint8."""
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    scale = shared_scale([r.anomaly for r in results])
    n = len(results)
    h, w = results[0].anomaly.shape
    cell = min(3.0, 12.0 / n)  # inches per column
    fig = Figure(figsize=(cell * n + 1.0, 3 * cell * h / w + 0.9), dpi=100)
    grid = fig.add_gridspec(3, n + 1, width_ratios=[1] * n + [0.05], wspace=0.05, hspace=0.12,
                            left=0.03, right=0.93, top=0.9, bottom=0.04)
    image = None
    for k, r in enumerate(results):
        s = scores(r.anomaly, r.ground_truth, threshold)
        title = r.label + (f"\nAP {s['ap']:.3f} · F1 {s['f1']:.3f}" if s else f"\nmax {float(r.anomaly.max()):.3f}")
        for row, (picture, kind) in enumerate(((r.shown_edit, None), (r.anomaly, "map"),
                                               (mask_picture(r.input, r.anomaly >= threshold, r.ground_truth), None))):
            ax = fig.add_subplot(grid[row, k])
            ax.set_xticks([])
            ax.set_yticks([])
            if kind == "map":
                image = ax.imshow(picture, cmap=CMAP, norm=Normalize(*scale), interpolation="nearest")
            else:
                ax.imshow(picture, interpolation="nearest")
            if row == 0:
                ax.set_title(title, fontsize=9)
            if k == 0:
                ax.set_ylabel(("edited", "anomaly map", f"≥ {threshold:.3f}")[row], fontsize=9)
    bar = fig.add_subplot(grid[1, n])
    fig.colorbar(image, cax=bar)
    bar.tick_params(labelsize=8)
    bar.set_title("score", fontsize=8)
    return figure_array(fig)


def result_zip(result: Result, path: Path, frames=None) -> Path:
    """"Download all": the images (PNG: ``edited`` = the raw edit resized to the input, which the
    analysis compares; ``edited_composite`` = what the page shows), the maps (.npy float32: the
    anomaly map, the RGB difference, the samples' standard deviation ``uncertainty``),
    settings.json (the library's values, as in command.txt), domain.json (the domain check, where
    there is one) and command.txt. Out of domain, every map PNG carries the mark burned in
    (:func:`marked`)."""
    def png(array: np.ndarray) -> bytes:
        buffer = io.BytesIO()
        Image.fromarray(array).save(buffer, format="PNG", compress_level=1)
        return buffer.getvalue()

    def npy(array: np.ndarray) -> bytes:
        buffer = io.BytesIO()
        np.save(buffer, array)
        return buffer.getvalue()

    scale = shared_scale([result.anomaly])
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        for name, picture in (("input", result.input), ("edited", result.edited),
                              ("edited_composite", result.composite),
                              ("edited_model_resolution", result.edited_model),
                              ("anomaly_map", marked(map_picture(result.anomaly, scale), result)),
                              ("anomaly_overlay", marked(overlay(result.input, map_picture(result.anomaly, scale),
                                                                 0.55), result)),
                              ("rgb_difference", marked(heatmap(result.rgb_difference, vmin=0.0, cmap=CMAP), result)),
                              ("segments", result.segments), ("feature_view", marked(result.tsne, result)),
                              ("uncertainty", None if result.uncertainty is None
                               else marked(uncertainty_picture(result.uncertainty)[0], result))):
            if picture is not None:
                archive.writestr(f"{name}.png", png(picture), compress_type=zipfile.ZIP_STORED)
        archive.writestr("anomaly.npy", npy(result.anomaly.astype(np.float32)))
        archive.writestr("rgb_difference.npy", npy(result.rgb_difference.astype(np.float32)))
        if result.uncertainty is not None:
            archive.writestr("uncertainty.npy", npy(result.uncertainty.astype(np.float32)))
        if result.domain is not None:
            archive.writestr("domain.json", json.dumps(result.domain, indent=2, default=str) + "\n")
        if result.ground_truth is not None:
            archive.writestr("ground_truth.png", png(result.ground_truth.astype(np.uint8) * 255))
        archive.writestr("settings.json", json.dumps({"label": result.label,
                                                      "settings": result.library_settings or result.settings,
                                                      "timings_s": result.timings}, indent=2, default=str) + "\n")
        archive.writestr("command.txt", result.command + "\n")
        if frames is not None and len(frames):
            archive.writestr("steps_x_t.npy", npy(np.stack(frames.x_t)))
            archive.writestr("steps_mu0.npy", npy(np.stack(frames.mu0)))
            archive.writestr("steps_grad_norm.npy", npy(np.stack(frames.grad_maps)))
    return path
