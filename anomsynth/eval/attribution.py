"""Failure attribution: for every ground-truth component the default method misses, which stage failed.

A GT component ``k`` (after the F1* size rules) is *missed* when its sIoU at the chosen
threshold (the weighted best-pixel-F1 threshold ``t`` of the run) is below ``SIOU_MISSED = 0.5``
(the middle of F1*'s sIoU thresholds 0.25...0.75). Its cause, checked in this order:

1. ``edit_kept`` -- the edit did not remove it: the RGB change inside ``k`` is less than
   ``EDIT_RATIO = 2`` times the change elsewhere. RGB change per pixel ``d = |x_in - x_edit|_2 / sqrt 3``
   (in [0, 1]; the edit resized to the input bilinearly); the ratio is ``mean d over k`` divided by
   ``mean d over non-void pixels outside every GT anomaly``.
2. ``features_missed`` -- the edit changed it, but the raw (pre-segment) anomaly score is low: its
   mean over ``k`` is below ``t``.
3. ``segments_diluted`` -- the raw score is high (mean >= ``t``) but the segment-averaged map's
   mean over ``k`` is below ``t``.
4. ``extent_wrong`` -- none of these: the final map's mean over ``k`` is >= ``t`` as well, and the
   sIoU is low because the predicted region is too large, merged with others or fragmented.

The four counts add up to the missed components.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from anomsynth.eval.metrics import SizeRules, frame_components

SIOU_MISSED = 0.5
EDIT_RATIO = 2.0
CAUSES = ("edit_kept", "features_missed", "segments_diluted", "extent_wrong")
CAUSE_TEXT = {
    "edit_kept": "the edit did not remove it (RGB change inside < 2x the change elsewhere)",
    "features_missed": "edit changed it, raw feature distance low (raw mean < threshold)",
    "segments_diluted": "raw score high, segment mean low (final mean < threshold <= raw mean)",
    "extent_wrong": "detected (final mean >= threshold) but the predicted region's extent is wrong",
}
FAILURES_PER_CAUSE = 3


def rgb_change(image: torch.Tensor, edited) -> np.ndarray:
    """``(H, W)`` per-pixel RGB distance in [0, 1] between ``image (3, H, W)`` and ``edited
    (3, h, w)`` (resized bilinearly to the image); for ``(N, 3, h, w)`` (N samples) the mean
    over the samples."""
    edited = torch.as_tensor(np.asarray(edited), dtype=torch.float32)
    edited = edited[None] if edited.ndim == 3 else edited
    if tuple(edited.shape[-2:]) != tuple(image.shape[-2:]):
        edited = F.interpolate(edited, size=tuple(image.shape[-2:]), mode="bilinear", align_corners=False)
    d = (image.float()[None] - edited).square().sum(1).sqrt() / np.sqrt(3.0)
    return d.clamp(0, 1).mean(0).numpy()


def classify(change_ratio: float, raw_mean: float, final_mean: float, threshold: float) -> str:
    """The cause of one missed component (see the module docstring)."""
    if change_ratio < EDIT_RATIO:
        return "edit_kept"
    if raw_mean < threshold:
        return "features_missed"
    if final_mean < threshold:
        return "segments_diluted"
    return "extent_wrong"


def attribute_frame(change: np.ndarray, raw: np.ndarray, final: np.ndarray, ood: np.ndarray, void: np.ndarray,
                    threshold: float, rules: SizeRules, weight: np.ndarray | None = None) -> list[dict]:
    """Missed GT components of one frame with their cause. ``change`` / ``raw`` / ``final``
    ``(H, W)`` (RGB change, score before and after the segment mean); ``final >= threshold`` is
    the prediction. Returns one dict per missed component (ids of ``frame.gt_labels``)."""
    frame = frame_components(final >= threshold, ood, void, weight, rules)
    elsewhere = ~np.asarray(ood, bool) & ~np.asarray(void, bool)
    background = float(change[elsewhere].mean()) if elsewhere.any() else 0.0
    missed = []
    for k, siou in zip(frame.gt_ids, frame.siou):
        if siou >= SIOU_MISSED:
            continue
        inside = frame.gt_labels == k
        change_in = float(change[inside].mean())
        ratio = change_in / background if background > 0 else (float("inf") if change_in > 0 else 0.0)
        raw_mean, final_mean = float(raw[inside].mean()), float(final[inside].mean())
        rows, cols = np.nonzero(inside)
        missed.append({"component": int(k), "pixels": int(inside.sum()), "siou": float(siou),
                       "change_ratio": ratio, "raw_mean": raw_mean, "final_mean": final_mean,
                       "cause": classify(ratio, raw_mean, final_mean, threshold),
                       "bbox": [int(rows.min()), int(rows.max()) + 1, int(cols.min()), int(cols.max()) + 1]})
    return missed


def severity(case: dict, threshold: float) -> float:
    """Larger = a clearer case of its cause (used to pick the worst cases to show)."""
    cause = case["cause"]
    if cause == "edit_kept":
        return -case["change_ratio"]
    if cause == "features_missed":
        return threshold - case["raw_mean"]
    if cause == "segments_diluted":
        return case["raw_mean"] - case["final_mean"]
    return -case["siou"]


def summarize(cases: list[dict], threshold: float, per_cause: int = FAILURES_PER_CAUSE) -> dict:
    """Counts per cause and the worst ``per_cause`` cases of each."""
    counts = {c: sum(1 for x in cases if x["cause"] == c) for c in CAUSES}
    worst = {c: sorted((x for x in cases if x["cause"] == c), key=lambda x: -severity(x, threshold))[:per_cause]
             for c in CAUSES}
    return {"n_missed": len(cases), "counts": counts, "worst": worst}


def _widen(a: int, b: int, size: int, minimum: int) -> slice:
    extra = max(0, minimum - (b - a))
    return slice(max(0, a - extra // 2), min(size, b + extra - extra // 2))


def _crop(bbox, shape, margin: int = 8, minimum: int = 24) -> tuple[slice, slice]:
    """Rows / columns around ``bbox`` = [r0, r1, c0, c1] with a margin, at least ``minimum`` px."""
    r0, r1, c0, c1 = bbox
    return (_widen(r0 - margin, r1 + margin, shape[0], minimum), _widen(c0 - margin, c1 + margin, shape[1], minimum))


def crop_score_range(lo: float, threshold: float) -> tuple[float, float]:
    """Colour scale of the crops' maps: from the run's lowest score to twice the threshold's
    distance above it, so the threshold sits at mid-scale (bright = predicted anomalous)."""
    return lo, lo + 2 * max(threshold - lo, 1e-12)


def write_crop(path: Path, image: torch.Tensor, edited, raw: np.ndarray, final: np.ndarray, gt: np.ndarray,
               component: np.ndarray, bbox, score_range, title: str) -> Path:
    """A small PNG: input | edit | raw map | final map | GT (the component white, other
    anomalies grey), cropped around ``bbox``. Both maps share one colour scale ``score_range``
    = (vmin, vmax); :func:`crop_score_range` puts the threshold at mid-scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, cols = _crop(bbox, gt.shape)
    edited = torch.as_tensor(np.asarray(edited), dtype=torch.float32)
    edited = edited[0] if edited.ndim == 4 else edited  # the first sample's edit
    if tuple(edited.shape[-2:]) != tuple(image.shape[-2:]):
        edited = F.interpolate(edited[None], size=tuple(image.shape[-2:]), mode="bilinear", align_corners=False)[0]
    gt_view = np.where(component, 1.0, np.where(gt, 0.45, 0.0))
    panels = [
        ("input", image.permute(1, 2, 0).numpy(), None),
        ("edit", edited.clamp(0, 1).permute(1, 2, 0).numpy(), None),
        ("raw map", raw, "magma"),
        ("final map", final, "magma"),
        ("GT", gt_view, "gray"),
    ]
    fig, axes = plt.subplots(1, 5, figsize=(8.5, 2.2))
    for ax, (name, data, cmap) in zip(axes, panels):
        kwargs = {"cmap": cmap, "vmin": score_range[0], "vmax": score_range[1]} if cmap == "magma" else {}
        if cmap == "gray":
            kwargs = {"cmap": "gray", "vmin": 0, "vmax": 1}
        ax.imshow(data[rows, cols], interpolation="nearest", **kwargs)
        ax.set_title(name, fontsize=8)
        ax.axis("off")
    fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


__all__ = ["SIOU_MISSED", "EDIT_RATIO", "CAUSES", "CAUSE_TEXT", "rgb_change", "classify", "attribute_frame",
           "summarize", "crop_score_range", "write_crop"]
