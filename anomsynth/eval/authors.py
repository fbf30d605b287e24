"""The authors' own metric definitions (``eval --metric-variant authors``), from their public code.

Read in ``xinyunsunshine/Tiny-Anomaly-by-Synthesis`` (commit 2b878801e87f):
``experiment/eval.py`` (class ``PReval``: ``weighted_pixel_metric``, ``calculate_weighted_aucpr``,
``weighted_obj_metric``), ``experiment/object_metric.py`` (``relabel_connected_components``,
``calculate_weighted``), ``experiment/freq_label.py`` (``freq_dict`` / ``img_freq_dict``: per-class
frequencies) and ``experiment/eval_way.py`` (the settings used: ``freq_types = ['image']``,
``weighted_auprc = weighted_obj = True``, ``obj_thresh_segsize = 500``,
``obj_thresh_p = linspace(0.2, 0.9, 8)``). Implemented here from those facts, not copied.

**Soft labels.** A pixel of class ``c`` gets the label ``y = 1 - f_c``, where ``f_c`` is the class's
*image frequency*: the fraction of training images that contain class ``c`` (``img_freq_dict``).
Anomaly classes never appear in ID training, so their ``y = 1`` (forced to 1 here); a class on
nearly every training image (grass) gets ``y`` near 0. Void pixels leave the AUC-PR.

**Weighted AUC-PR** (``calculate_weighted_aucpr``): pixels sorted by score, one point per distinct
score ``s``: ``TP(s) = sum of y`` over pixels scoring ``>= s``, ``N(s)`` = their *count*,
precision ``TP / N``, recall ``TP / sum y``. Precision is made monotone (each point takes the
largest precision at any lower threshold), the curve is cut at the first point of full recall,
(recall 0, precision 1) is added, and the area is the trapezoid rule (``np.trapz``). Their tables
also divide it by the same area for a *perfect* map (score = ``y`` itself; constant ``auprc_norm``
in ``weighted_pixel_metric``); we report both, the perfect map's area computed on the same images.

**Weighted segment F1** (``weighted_obj_metric`` + ``calculate_weighted``; the authors' "F1*"):
the map is divided by its maximum over all evaluated images; the *label image* is cut into
segments = 8-connected components of each class (void skipped) with at least 500 px (at
550x688; scaled by area here, floor 4 px: 7 px at 64x80); pixels in no kept segment form one more
segment (label 0 in their code), whose ``y`` is that of its first pixel in row-major order. Each
segment is predicted anomalous when its mean normalised score exceeds ``tau``; then
``TP += y, FP += 1 - y`` if predicted, else ``FN += y, TN += 1 - y``, summed over images, for
``tau`` in 0.2, 0.3, ..., 0.9; ``F1(tau) = 2TP / (2TP + FN + FP)`` and the score is the best
``tau``'s. It is a segment classification score, not SMIYC's component F1* (no sIoU).

Not implemented: their unweighted ``obj_metric`` (SMIYC's sIoU F1 with 500 px for predicted and GT
components, at the best of the same 8 normalised thresholds; ``eval_way.py`` runs it with
``obj = False``). Our "F1* (paper rules)" uses the same size rule at the best-pixel-F1 threshold.
"""

from __future__ import annotations

import numpy as np

from anomsynth.eval.metrics import AUTHORS_FRAME_PIXELS, AUTHORS_SEGMENT_SIZE, EIGHT_CONNECTED, MIN_COMPONENT_FLOOR

SEGMENT_THRESHOLDS = np.linspace(0.2, 0.9, 8)


def image_frequency_labels(image_counts, frames: int, ood_ids) -> np.ndarray:
    """``(n_classes,)`` soft labels ``1 - f_c``, ``f_c`` = training frames containing class c /
    ``frames``; anomaly classes 1."""
    f = np.asarray(image_counts, np.float64) / max(int(frames), 1)
    y = np.clip(1.0 - f, 0.0, 1.0)
    y[[i for i in ood_ids if i < len(y)]] = 1.0
    return y


def segment_size(height: int, width: int, floor: int = MIN_COMPONENT_FLOOR) -> int:
    """The authors' 500 px (at 550x688) scaled to ``height x width`` by area, at least ``floor``."""
    return max(floor, round(AUTHORS_SEGMENT_SIZE * height * width / AUTHORS_FRAME_PIXELS))


# ------------------------------------------------------------------------------------------
# Weighted AUC-PR


def _auprc_from_points(y_cum: np.ndarray, n_cum: np.ndarray) -> float:
    """Area of the authors' curve from cumulative soft-label mass and pixel count at each
    distinct threshold (highest first)."""
    total = y_cum[-1]
    if total <= 0:
        return float("nan")
    precision = y_cum / n_cum
    precision = np.maximum.accumulate(precision[::-1])[::-1]  # largest precision at any lower threshold
    full = int(np.searchsorted(y_cum, total * (1 - 1e-12)))  # first point of full recall
    recall = np.concatenate([[0.0], y_cum[:full + 1] / total])
    precision = np.concatenate([[1.0], precision[:full + 1]])
    return float(np.sum(np.diff(recall) * (precision[1:] + precision[:-1]) / 2))


def weighted_auprc(scores, soft, valid=None) -> float:
    """Exact authors' weighted AUC-PR of ``scores`` against soft labels ``soft`` (same shape);
    ``valid`` bool mask of pixels that count (default all). Sorts every pixel: small inputs."""
    s = np.asarray(scores, np.float64).ravel()
    y = np.asarray(soft, np.float64).ravel()
    if valid is not None:
        keep = np.asarray(valid, bool).ravel()
        s, y = s[keep], y[keep]
    order = np.argsort(-s, kind="mergesort")
    s, y = s[order], y[order]
    last = np.r_[np.nonzero(np.diff(s))[0], len(s) - 1]  # last index of each distinct score
    return _auprc_from_points(np.cumsum(y)[last], (last + 1).astype(np.float64))


def auprc_binned(y_mass: np.ndarray, count: np.ndarray) -> np.ndarray:
    """The same area from score histograms: ``y_mass`` / ``count`` ``(..., bins)`` (ascending
    score bins: sum of soft labels, number of pixels) -> ``(...)``. One point per bin."""
    y = np.asarray(y_mass, np.float64)[..., ::-1]
    n = np.asarray(count, np.float64)[..., ::-1]
    y_cum, n_cum = np.cumsum(y, -1), np.cumsum(n, -1)
    total = y_cum[..., -1:]
    with np.errstate(invalid="ignore", divide="ignore"):
        # before the first pixel: precision 1 (the (0, 1) start); an empty bin repeats its predecessor
        precision = np.where(n_cum > 0, y_cum / n_cum, 1.0)
        precision = np.maximum.accumulate(precision[..., ::-1], -1)[..., ::-1]
        recall = np.where(total > 0, y_cum / total, np.nan)
    previous_p = np.concatenate([np.ones_like(precision[..., :1]), precision[..., :-1]], -1)
    previous_r = np.concatenate([np.zeros_like(recall[..., :1]), recall[..., :-1]], -1)
    area = np.sum((recall - previous_r) * (precision + previous_p) / 2, -1)
    return np.where(total[..., 0] > 0, area, np.nan)


# ------------------------------------------------------------------------------------------
# Weighted segment F1


def label_segments(label: np.ndarray, min_size: int, void_ids=(0,)) -> np.ndarray:
    """``(H, W)`` int32: 8-connected components of each non-void class with >= ``min_size`` px,
    numbered 1, 2, ... class by class (ascending id); every other pixel 0."""
    from scipy.ndimage import label as connected

    label = np.asarray(label)
    out = np.zeros(label.shape, np.int32)
    next_id = 1
    for value in np.unique(label):
        if value in void_ids:
            continue
        ids, n = connected(label == value, structure=EIGHT_CONNECTED)
        sizes = np.bincount(ids.ravel(), minlength=n + 1)
        for k in range(1, n + 1):
            if sizes[k] >= min_size:
                out[ids == k] = next_id
                next_id += 1
    return out


def segment_tallies(segments: np.ndarray, scores: np.ndarray, soft: np.ndarray,
                    thresholds: np.ndarray = SEGMENT_THRESHOLDS) -> np.ndarray:
    """``(4, T)`` TP / FP / FN / TN of one image: ``segments`` from :func:`label_segments`
    (0 = the rest, one more segment when present), ``scores`` normalised by the dataset maximum,
    ``soft`` per-pixel soft labels; a segment's label is that of its first pixel (row-major)."""
    seg = np.asarray(segments).ravel()
    s = np.asarray(scores, np.float64).ravel()
    y = np.asarray(soft, np.float64).ravel()
    ids, first, size = np.unique(seg, return_index=True, return_counts=True)
    means = np.bincount(np.searchsorted(ids, seg), weights=s, minlength=len(ids)) / size
    p = y[first]
    above = means[None, :] > np.asarray(thresholds)[:, None]  # (T, segments)
    return np.stack([(above * p).sum(1), (above * (1 - p)).sum(1), (~above * p).sum(1), (~above * (1 - p)).sum(1)])


def segment_f1(tallies: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(..., 4, T)`` summed tallies -> (best F1 over the thresholds ``(...)``, its index)."""
    t = np.asarray(tallies, np.float64)
    tp, fp, fn = t[..., 0, :], t[..., 1, :], t[..., 2, :]
    with np.errstate(invalid="ignore", divide="ignore"):
        f1 = np.where(2 * tp + fn + fp > 0, 2 * tp / (2 * tp + fn + fp), 0.0)
    return f1.max(-1), f1.argmax(-1)


__all__ = ["SEGMENT_THRESHOLDS", "image_frequency_labels", "segment_size", "weighted_auprc", "auprc_binned",
           "label_segments", "segment_tallies", "segment_f1"]
