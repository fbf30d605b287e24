"""Metrics of anomaly maps against OOD ground truth: pixel AUC-PR, best pixel F1, and SMIYC's F1*.

Conventions (every function here):

- ``scores`` ``(H, W)`` float, higher = more anomalous; ``ood`` ``(H, W)`` bool ground truth;
  ``weight`` ``(H, W)`` float per-pixel weight, 0 = ignored (void). Pixels of weight 0 leave every
  metric (as in scikit-learn, whose curves drop zero-weight samples).
- **Class-frequency weights** (paper Sec. VI-B, "we weight the classes in C_ID by their frequency
  in the training dataset"): let ``f_c`` be the fraction of the training set's non-void ID pixels
  that belong to ID class ``c`` (so ``sum_c f_c = 1``). An ID pixel of class ``c`` gets weight

      w_c = f_c / sum_{c' in ID} f_{c'}^2

  i.e. proportional to its class's training frequency, normalised so that the mean weight of an
  ID pixel *drawn from the training distribution* is ``sum_c f_c w_c = 1``. With equally frequent
  classes every weight is 1 (the unweighted metric); a false alarm on a common class (grass)
  costs more than one on a rare class (rock-bed). OOD pixels weigh 1; void pixels 0; an ID class
  never seen in training weighs 0 (it is ignored). :func:`class_weights` builds the table.
- **AUC-PR** two ways: ``ap`` is average precision exactly as scikit-learn defines it
  (``sum_n (R_n - R_{n-1}) P_n`` over the thresholds, no interpolation); ``auc_trapz`` is the
  trapezoid area under the same (recall, precision) points plus (0, 1) — the convention of
  SegmentMeIfYouCan's code and anomalib. Tables lead with ``ap``.
- **AUROC** and **FPR95** (SegmentMeIfYouCan's pixel figures, ``SegmentMeIfYouCan/
  road-anomaly-benchmark`` at commit 1c7804e, ``road_anomaly_benchmark/metrics/
  pixel_classification_curves.py`` ``curves_from_cmats``): from the highest threshold down, one
  point per distinct score (tied scores enter together), TPR = TP / P and FPR = FP / N; AUROC is
  the trapezoid area through (0, 0) and those points (``np.trapz(tpr, fpr)``; equal to
  scikit-learn's ``roc_auc_score``); FPR95 is the FPR at the first point whose TPR reaches 0.95
  (``fp_rates[searchsorted(tp_rates, 0.95)]``). Weighted like AUC-PR (P and N are weight sums).
- **Best pixel F1**: ``max over thresholds of 2PR / (P + R)`` (weighted like AUC-PR). Reported
  separately from F1*, never under its name.
- **F1\\*** (SegmentMeIfYouCan, Chan et al. 2021, component level): the map is thresholded at the
  best-pixel-F1 threshold of the whole dataset (as the benchmark does); predicted pixels on void
  are dropped; 8-connected components of the prediction and of the OOD ground truth; predicted
  components smaller than ``min_pred_size`` pixels are discarded; ground-truth components
  smaller than ``min_gt_size`` pixels become void (ignored). Per ground-truth component ``k``,
  with ``P(k)`` the predicted components that touch it::

      sIoU(k) = |k ∩ P(k)| / |(k ∪ P(k)) \\ A(k)|,  A(k) = pixels of other GT components

  and per predicted component ``p``: ``PPV(p) = |p ∩ GT| / |p|``. At each sIoU threshold
  ``tau`` in 0.25, 0.30, ..., 0.75 (11 values): TP = #GT components with sIoU >= tau,
  FN = the others, FP = #predicted components with PPV < tau, summed over all frames;
  ``F1(tau) = 2 TP / (2 TP + FN + FP)``; F1* is the mean over tau; ``f1_25``, ``f1_50``,
  ``f1_75`` are F1 at tau = 0.25, 0.5, 0.75. ``siou_gt`` is the mean sIoU over all GT components
  of all frames and ``ppv`` the mean PPV over all predicted components (SMIYC's ``sIoU_gt`` and
  ``prec_pred``, ``road_anomaly_benchmark/metrics/instance_segmentation.py`` at commit 50575a9,
  ``segment_metrics`` and ``MetricSegment.aggregate``). Weighted F1* replaces every
  pixel count ``|.|`` by the sum of the pixels' weights (GT pixels weigh 1, so only predicted
  pixels on ID classes are re-weighted); with unit weights it is exactly SMIYC's number.
- **Size rules at the evaluated resolution** (:class:`SizeRules`): ``smiyc`` = SMIYC's 500 / 100 px
  (predicted / GT, on 2048x1024 frames) scaled by image area, ``paper`` = the authors' 500 px
  segments (both, on 550x688 RUGD frames) scaled by area; both never below 4 px
  (``MIN_COMPONENT_FLOOR``). At 64x80: smiyc 4 / 4 px, paper 7 / 7 px. Tables report F1* under both.

Streaming: :class:`PixelHistogram` accumulates weighted positive/negative counts in fixed bins
image by image (memory flat in the number of images); its AP / trapezoid / best F1 equal the
exact scikit-learn figures whenever no bin mixes different scores (tested), and differ by the bin
width otherwise. :class:`ComponentCounts` accumulates F1* frame by frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from anomsynth.eval import bootstrap as B
from anomsynth.eval.component_f1 import (  # noqa: F401 (re-exported: the F1* half lives there)
    AUTHORS_FRAME_PIXELS,
    AUTHORS_SEGMENT_SIZE,
    EIGHT_CONNECTED,
    MIN_COMPONENT_FLOOR,
    SIOU_THRESHOLDS,
    SMIYC_FRAME_PIXELS,
    SMIYC_MIN_GT_SIZE,
    SMIYC_MIN_PRED_SIZE,
    ComponentCounts,
    FrameComponents,
    SizeRules,
    f1_star,
    frame_components,
)

DEFAULT_BINS = 1 << 16


# ------------------------------------------------------------------------------------------
# Class-frequency weights


def class_weights(pixel_counts: np.ndarray, ood_ids, void_ids=(0,)) -> np.ndarray:
    """Per-class weight table from training pixel counts ``(n_classes,)`` (see module docstring).

    Returns ``(n_classes,)`` float64: ID class c -> ``f_c / sum f^2``; OOD ids -> 1; void -> 0.
    """
    counts = np.asarray(pixel_counts, dtype=np.float64).copy()
    n = len(counts)
    is_ood = np.zeros(n, bool)
    is_ood[[i for i in ood_ids if i < n]] = True
    is_void = np.zeros(n, bool)
    is_void[[i for i in void_ids if i < n]] = True
    is_id = ~is_ood & ~is_void
    total = counts[is_id].sum()
    weights = np.zeros(n, np.float64)
    if total > 0:
        f = np.where(is_id, counts / total, 0.0)
        weights = f / np.square(f).sum()
    weights[is_ood] = 1.0
    weights[is_void] = 0.0
    return weights


def pixel_weights(label: np.ndarray, table: np.ndarray | None, ood: np.ndarray, void: np.ndarray) -> np.ndarray:
    """``(H, W)`` weights: ``table[label]`` (or 1 everywhere when ``table`` is None), OOD 1, void 0."""
    if table is None:
        w = np.ones(label.shape, np.float64)
    else:
        w = np.asarray(table, np.float64)[label]
    w = np.where(ood, 1.0, w)
    return np.where(void, 0.0, w)


# ------------------------------------------------------------------------------------------
# Exact pixel metrics (scikit-learn), for small inputs and as the reference of the binned ones


def _flat(scores, ood, weight):
    s = np.asarray(scores, np.float64).ravel()
    y = np.asarray(ood, bool).ravel()
    w = np.ones_like(s) if weight is None else np.asarray(weight, np.float64).ravel()
    keep = w > 0
    return s[keep], y[keep], w[keep]


def average_precision(scores, ood, weight=None) -> float:
    """scikit-learn's average precision of ``scores`` against ``ood`` (nan without OOD pixels)."""
    from sklearn.metrics import average_precision_score

    s, y, w = _flat(scores, ood, weight)
    if not y.any():
        return float("nan")
    return float(average_precision_score(y, s, sample_weight=w))


def pr_curve(scores, ood, weight=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """scikit-learn's precision_recall_curve: (precision, recall, thresholds)."""
    from sklearn.metrics import precision_recall_curve

    s, y, w = _flat(scores, ood, weight)
    return precision_recall_curve(y, s, sample_weight=w)


def pr_auc_trapezoid(scores, ood, weight=None) -> float:
    """Trapezoid area under scikit-learn's PR points (SMIYC / anomalib convention)."""
    from sklearn.metrics import auc

    s, y, w = _flat(scores, ood, weight)
    if not y.any():
        return float("nan")
    precision, recall, _ = pr_curve(s, y, w)
    return float(auc(recall, precision))


def auroc(scores, ood, weight=None) -> float:
    """scikit-learn's ROC AUC (nan without OOD or without ID pixels)."""
    from sklearn.metrics import roc_auc_score

    s, y, w = _flat(scores, ood, weight)
    if not y.any() or y.all():
        return float("nan")
    return float(roc_auc_score(y, s, sample_weight=w))


def fpr_at_tpr(scores, ood, weight=None, tpr_level: float = 0.95) -> float:
    """FPR at the highest threshold whose TPR reaches ``tpr_level``, from scikit-learn's full ROC
    curve (every distinct score a point; nan without OOD or without ID pixels)."""
    from sklearn.metrics import roc_curve

    s, y, w = _flat(scores, ood, weight)
    if not y.any() or y.all():
        return float("nan")
    fpr, tpr, _ = roc_curve(y, s, sample_weight=w, drop_intermediate=False)
    return float(fpr[int(np.argmax(tpr >= tpr_level))])


def best_f1(scores, ood, weight=None) -> tuple[float, float]:
    """(best pixel F1 over thresholds, its threshold: predict OOD where score >= threshold)."""
    s, y, w = _flat(scores, ood, weight)
    if not y.any():
        return float("nan"), float("nan")
    precision, recall, thresholds = pr_curve(s, y, w)
    p, r = precision[:-1], recall[:-1]
    with np.errstate(invalid="ignore", divide="ignore"):
        f1 = np.where(p + r > 0, 2 * p * r / (p + r), 0.0)
    k = int(np.argmax(f1))
    return float(f1[k]), float(thresholds[k])


# ------------------------------------------------------------------------------------------
# Streaming pixel metrics: fixed bins


@dataclass
class PixelHistogram:
    """Weighted OOD (``pos``) and ID (``neg``) mass per score bin; bins are ``bins`` equal
    intervals of ``[lo, hi]`` (scores outside are clipped into the end bins).

    Bin ``k`` is predicted OOD at threshold bin ``t`` when ``k >= t``; the threshold value is the
    bin's lower edge ``lo + t * (hi - lo) / bins``. Histograms with equal (lo, hi, bins) merge by
    addition, so shards can be combined in any order.
    """

    lo: float
    hi: float
    bins: int = DEFAULT_BINS
    pos: np.ndarray = field(default=None, repr=False)
    neg: np.ndarray = field(default=None, repr=False)

    def __post_init__(self):
        self.lo, self.hi, self.bins = float(self.lo), float(self.hi), int(self.bins)
        if not np.isfinite(self.lo) or not np.isfinite(self.hi) or self.hi < self.lo:
            raise ValueError(f"bad histogram range [{self.lo}, {self.hi}]")
        if self.bins < 1:
            raise ValueError("bins must be >= 1")
        if self.pos is None:
            self.pos = np.zeros(self.bins, np.float64)
        if self.neg is None:
            self.neg = np.zeros(self.bins, np.float64)

    def bin_index(self, scores: np.ndarray) -> np.ndarray:
        """Bin of each score (same shape, int64), monotone non-decreasing in the score."""
        s = np.asarray(scores, np.float64)
        if self.hi == self.lo:
            return np.zeros(s.shape, np.int64)
        k = np.floor((s - self.lo) * (self.bins / (self.hi - self.lo)))
        return np.clip(np.nan_to_num(k, nan=0.0), 0, self.bins - 1).astype(np.int64)

    def threshold(self, k: int) -> float:
        """Score value of threshold bin ``k`` (its lower edge)."""
        return self.lo + k * (self.hi - self.lo) / self.bins

    def update(self, scores: np.ndarray, ood: np.ndarray, weight: np.ndarray | None = None) -> None:
        """Add one image: ``(H, W)`` scores, ``(H, W)`` bool OOD, ``(H, W)`` weights (None = 1)."""
        k = self.bin_index(scores).ravel()
        y = np.asarray(ood, bool).ravel()
        w = np.ones(k.shape, np.float64) if weight is None else np.asarray(weight, np.float64).ravel()
        self.pos += np.bincount(k[y], weights=w[y], minlength=self.bins)
        self.neg += np.bincount(k[~y], weights=w[~y], minlength=self.bins)

    def merge(self, other: PixelHistogram) -> PixelHistogram:
        if (other.lo, other.hi, other.bins) != (self.lo, self.hi, self.bins):
            raise ValueError("histograms with different bins cannot be merged")
        self.pos += other.pos
        self.neg += other.neg
        return self

    def curve(self) -> dict[str, np.ndarray]:
        """PR points from the highest occupied bin down: ``precision``, ``recall``, ``bin`` and
        ``threshold`` per point (thresholds descending), as scikit-learn's but without (0, 1)."""
        occupied = np.nonzero((self.pos + self.neg) > 0)[0][::-1]
        tp = np.cumsum(self.pos[occupied])
        fp = np.cumsum(self.neg[occupied])
        total = self.pos.sum()
        with np.errstate(invalid="ignore", divide="ignore"):
            precision = np.where(tp + fp > 0, tp / (tp + fp), 0.0)
            recall = tp / total if total > 0 else np.ones_like(tp)
        thresholds = np.array([self.threshold(int(k)) for k in occupied]) if len(occupied) else np.zeros(0)
        return {"precision": precision, "recall": recall, "bin": occupied, "threshold": thresholds}

    @property
    def n_positive(self) -> float:
        return float(self.pos.sum())

    def average_precision(self) -> float:
        if self.n_positive <= 0:
            return float("nan")
        c = self.curve()
        recall_prev = np.concatenate([[0.0], c["recall"][:-1]])
        return float(np.sum((c["recall"] - recall_prev) * c["precision"]))

    def auc_trapezoid(self) -> float:
        if self.n_positive <= 0:
            return float("nan")
        c = self.curve()
        recall = np.concatenate([[0.0], c["recall"]])
        precision = np.concatenate([[1.0], c["precision"]])
        return float(np.sum(np.diff(recall) * (precision[1:] + precision[:-1]) / 2))

    def auroc(self) -> float:
        return float(B.auroc_binned(self.pos, self.neg))

    def fpr_at_tpr(self, tpr_level: float = 0.95) -> float:
        return float(B.fpr_at_tpr_binned(self.pos, self.neg, tpr_level))

    def best_f1(self) -> tuple[float, int, float]:
        """(best pixel F1, its threshold bin, its threshold value)."""
        if self.n_positive <= 0:
            return float("nan"), 0, float("nan")
        c = self.curve()
        p, r = c["precision"], c["recall"]
        with np.errstate(invalid="ignore", divide="ignore"):
            f1 = np.where(p + r > 0, 2 * p * r / (p + r), 0.0)
        i = len(f1) - 1 - int(np.argmax(f1[::-1]))  # ties: the lowest threshold, as argmax over sklearn's order
        return float(f1[i]), int(c["bin"][i]), float(c["threshold"][i])

    def summary(self) -> dict[str, float]:
        f1, k, t = self.best_f1()
        return {"ap": self.average_precision(), "auc_trapz": self.auc_trapezoid(), "auroc": self.auroc(),
                "fpr95": self.fpr_at_tpr(0.95), "best_pixel_f1": f1,
                "best_f1_threshold": t, "best_f1_bin": k, "ood_mass": self.n_positive,
                "id_mass": float(self.neg.sum())}


__all__ = [
    "SIOU_THRESHOLDS",
    "DEFAULT_BINS",
    "MIN_COMPONENT_FLOOR",
    "SizeRules",
    "PixelHistogram",
    "ComponentCounts",
    "FrameComponents",
    "class_weights",
    "pixel_weights",
    "average_precision",
    "pr_auc_trapezoid",
    "pr_curve",
    "auroc",
    "fpr_at_tpr",
    "best_f1",
    "frame_components",
    "f1_star",
]
