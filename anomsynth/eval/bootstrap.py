"""95% bootstrap intervals over images for pooled metrics (AP, AUC-PR, F1*), paired differences.

AP is not a mean over images: it is computed from all pixels pooled. So a resample draws
``n`` images with replacement and recomputes the pooled metric from per-image sufficient
statistics, kept for every image during the report's pass over the cache:

- **pixel metrics**: the image's weighted OOD (``pos``) and ID (``neg``) mass in
  ``COARSE_BINS = 1024`` fixed, equal-width bins over the method's score range in this run (the
  same range as the 65,536-bin histogram of the point estimate). A resample's pooled histogram is
  ``counts @ per_image`` (``counts`` = how often each image was drawn), and AP / trapezoid AUC
  follow from it exactly as from the fine histogram. Why fixed bins, not sorted scores: the pooled
  curve of a resample is then one matrix product, memory is ``n_images x 1024 x 2`` floats, and
  the coarse-bin AP of the full sample agrees with the exact AP to within a bin's precision
  change (tested: |coarse - exact| < 0.005 on continuous scores; the point estimate itself keeps
  the fine histogram).
- **F1\\***: the image's TP / FN / FP component tallies per sIoU threshold ``(3, 11)``; a resample
  sums them. The binarisation threshold stays the one chosen on the full sample (it is part of
  the method's operating point, not re-chosen per resample).

``N_RESAMPLES = 1000`` resamples from ``numpy.random.default_rng(seed)`` (seed 0 by default,
``--bootstrap-seed``). Intervals are percentile intervals (2.5th and 97.5th percentiles). The
same resampled images serve every method of a run, so "A vs B" differences are *paired*:
:func:`paired_difference` takes the per-resample values of both.
"""

from __future__ import annotations

import numpy as np

N_RESAMPLES = 1000
COARSE_BINS = 1024
LEVEL = 0.95


def resample_counts(n_images: int, n_resamples: int = N_RESAMPLES, seed: int = 0) -> np.ndarray:
    """``(B, n)`` int: how many times each image is drawn in each resample (each row sums to n)."""
    if n_images < 1 or n_resamples < 1:
        return np.zeros((0, max(n_images, 0)), np.int64)
    rng = np.random.default_rng(seed)
    return rng.multinomial(n_images, np.full(n_images, 1.0 / n_images), size=n_resamples)


def pooled(counts: np.ndarray, per_image: np.ndarray) -> np.ndarray:
    """Resampled sums: ``(B, n)`` counts x ``(n, ...)`` per-image statistics -> ``(B, ...)``."""
    per_image = np.asarray(per_image, np.float64)
    return np.tensordot(np.asarray(counts, np.float64), per_image, axes=(1, 0))


def _descending_precision(pos: np.ndarray, neg: np.ndarray):
    """Bins from the highest score down: (tp gain per bin, precision after each bin, total pos).
    Bins before the first occupied one get precision 1 (the curve's (0, 1) start); an empty bin
    repeats the previous precision (its cumulative counts do not change)."""
    p, q = pos[..., ::-1], neg[..., ::-1]
    tp, fp = np.cumsum(p, -1), np.cumsum(q, -1)
    with np.errstate(invalid="ignore", divide="ignore"):
        precision = np.where(tp + fp > 0, tp / (tp + fp), 1.0)
    return p, precision, tp[..., -1]


def average_precision_binned(pos: np.ndarray, neg: np.ndarray) -> np.ndarray:
    """AP (scikit-learn's definition on the bins) of histograms ``(..., bins)`` -> ``(...)``."""
    p, precision, total = _descending_precision(np.asarray(pos, np.float64), np.asarray(neg, np.float64))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, (p * precision).sum(-1) / total, np.nan)


def auc_trapezoid_binned(pos: np.ndarray, neg: np.ndarray) -> np.ndarray:
    """Trapezoid AUC-PR through (0, 1) and the bins' (recall, precision) points -> ``(...)``."""
    p, precision, total = _descending_precision(np.asarray(pos, np.float64), np.asarray(neg, np.float64))
    previous = np.concatenate([np.ones_like(precision[..., :1]), precision[..., :-1]], -1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, (p * (precision + previous) / 2).sum(-1) / total, np.nan)


def _descending_rates(pos: np.ndarray, neg: np.ndarray):
    """(TPR, FPR) after each bin from the highest score down, ``(..., bins)``, and the totals."""
    tp, fp = np.cumsum(pos[..., ::-1], -1), np.cumsum(neg[..., ::-1], -1)
    n_pos, n_neg = tp[..., -1:], fp[..., -1:]
    with np.errstate(invalid="ignore", divide="ignore"):
        return tp / n_pos, fp / n_neg, n_pos[..., 0], n_neg[..., 0]


def auroc_binned(pos: np.ndarray, neg: np.ndarray) -> np.ndarray:
    """Area under the ROC curve of histograms ``(..., bins)`` -> ``(...)``: the trapezoid through
    (0, 0) and each bin's (FPR, TPR), as SegmentMeIfYouCan's ``np.trapz(tpr, fpr)`` (tied scores,
    one bin, count half); nan without positives or negatives."""
    tpr, fpr, n_pos, n_neg = _descending_rates(np.asarray(pos, np.float64), np.asarray(neg, np.float64))
    zeros = np.zeros_like(tpr[..., :1])
    tpr, fpr = np.concatenate([zeros, tpr], -1), np.concatenate([zeros, fpr], -1)
    area = (np.diff(fpr, axis=-1) * (tpr[..., 1:] + tpr[..., :-1]) / 2).sum(-1)
    return np.where((n_pos > 0) & (n_neg > 0), area, np.nan)


def fpr_at_tpr_binned(pos: np.ndarray, neg: np.ndarray, tpr_level: float = 0.95) -> np.ndarray:
    """False-positive rate at the highest threshold whose TPR reaches ``tpr_level`` (FPR95 for
    0.95), as SegmentMeIfYouCan's ``fp_rates[searchsorted(tp_rates, 0.95)]``, of histograms
    ``(..., bins)`` -> ``(...)``; nan without positives or negatives."""
    tpr, fpr, n_pos, n_neg = _descending_rates(np.asarray(pos, np.float64), np.asarray(neg, np.float64))
    reached = tpr >= tpr_level
    first = np.argmax(reached, axis=-1)  # every curve ends at TPR 1, so some bin reaches the level
    value = np.take_along_axis(fpr, first[..., None], -1)[..., 0]
    return np.where((n_pos > 0) & (n_neg > 0), value, np.nan)


def ratio_of_sums(numerator: np.ndarray, denominator: np.ndarray) -> np.ndarray:
    """``numerator / denominator`` elementwise, nan where the denominator is 0 (a mean over
    components pooled from per-image sums: mean sIoU, mean PPV)."""
    n, d = np.asarray(numerator, np.float64), np.asarray(denominator, np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(d > 0, n / np.where(d > 0, d, 1.0), np.nan)


def f1_per_threshold_from_tallies(tallies: np.ndarray) -> np.ndarray:
    """``(..., 3, T)`` TP / FN / FP per sIoU threshold -> F1 ``(..., T)`` (nan where a threshold has
    no component at all)."""
    tp, fn, fp = (np.asarray(tallies, np.float64)[..., k, :] for k in range(3))
    return ratio_of_sums(2 * tp, 2 * tp + fn + fp)


def f1_star_from_tallies(tallies: np.ndarray) -> np.ndarray:
    """``(..., 3, T)`` TP / FN / FP per sIoU threshold -> F1* ``(...)`` (mean of F1 over T; nan
    when some threshold has no component at all)."""
    return f1_per_threshold_from_tallies(tallies).mean(-1)


def interval(samples: np.ndarray, level: float = LEVEL) -> list[float]:
    """Percentile interval ``[lo, hi]`` of bootstrap values (nan-aware; [nan, nan] if none)."""
    s = np.asarray(samples, np.float64)
    s = s[np.isfinite(s)]
    if len(s) == 0:
        return [float("nan"), float("nan")]
    tail = 100 * (1 - level) / 2
    lo, hi = np.percentile(s, [tail, 100 - tail])
    return [float(lo), float(hi)]


def intervals_separate(a_ci, b_ci) -> bool:
    """True when the intervals ``[lo, hi]`` do not overlap (either lies wholly above the other)."""
    (a_lo, a_hi), (b_lo, b_hi) = a_ci, b_ci
    if not all(np.isfinite([a_lo, a_hi, b_lo, b_hi])):
        return False
    return bool(a_lo > b_hi or b_lo > a_hi)


def paired_difference(a_point: float, b_point: float, a_samples: np.ndarray, b_samples: np.ndarray,
                      level: float = LEVEL) -> dict:
    """A - B with the interval of the per-resample differences (same resampled images for both).
    ``excludes_zero``: the interval lies wholly above or below 0."""
    lo, hi = interval(np.asarray(a_samples) - np.asarray(b_samples), level)
    return {"difference": float(a_point - b_point), "ci95": [lo, hi],
            "excludes_zero": bool(np.isfinite(lo) and (lo > 0 or hi < 0))}


__all__ = ["N_RESAMPLES", "COARSE_BINS", "resample_counts", "pooled", "average_precision_binned",
           "auc_trapezoid_binned", "auroc_binned", "fpr_at_tpr_binned", "ratio_of_sums",
           "f1_per_threshold_from_tallies", "f1_star_from_tallies", "interval", "intervals_separate",
           "paired_difference"]
