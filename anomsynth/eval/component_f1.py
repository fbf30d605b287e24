"""SMIYC's component-level F1* and the size rules at the evaluated resolution (definitions: the
docstring of :mod:`anomsynth.eval.metrics`, which re-exports everything here)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

SIOU_THRESHOLDS = np.linspace(0.25, 0.75, 11)
DEFAULT_BINS = 1 << 16
SMIYC_FRAME_PIXELS = 2048 * 1024  # Cityscapes-size frames the SMIYC size rules were set for
SMIYC_MIN_PRED_SIZE = 500  # anomaly track: predicted components smaller than this are discarded
SMIYC_MIN_GT_SIZE = 100  # anomaly track: ground-truth components smaller than this are ignored
AUTHORS_FRAME_PIXELS = 550 * 688  # RUGD frames as the authors evaluated them
AUTHORS_SEGMENT_SIZE = 500  # the authors' minimum segment size (predicted and ground truth), px at 550x688
MIN_COMPONENT_FLOOR = 4  # no size rule goes below 4 px: a 1-2 px blob is noise, not a component
EIGHT_CONNECTED = np.ones((3, 3), dtype=bool)


# ------------------------------------------------------------------------------------------
# SMIYC component-level F1*


@dataclass(frozen=True)
class SizeRules:
    """Minimum component sizes in pixels: predicted components below ``min_pred_size`` are
    discarded, ground-truth components below ``min_gt_size`` are ignored (made void)."""

    min_pred_size: int = SMIYC_MIN_PRED_SIZE
    min_gt_size: int = SMIYC_MIN_GT_SIZE
    name: str = field(default="custom", compare=False)

    @classmethod
    def scaled(cls, height: int, width: int, floor: int = MIN_COMPONENT_FLOOR) -> SizeRules:
        """SMIYC's anomaly-track rules (500 / 100 px on 2048x1024 frames) scaled by image area,
        never below ``floor`` px. At 2048x1024 exactly 500 / 100; at 64x80 the floor: 4 / 4."""
        area = height * width / SMIYC_FRAME_PIXELS
        return cls(max(floor, round(SMIYC_MIN_PRED_SIZE * area)), max(floor, round(SMIYC_MIN_GT_SIZE * area)), "smiyc")

    @classmethod
    def paper(cls, height: int, width: int, floor: int = MIN_COMPONENT_FLOOR) -> SizeRules:
        """The authors' rule (500 px segments, predicted and ground truth, on 550x688 RUGD frames)
        scaled by image area, never below ``floor`` px. At 64x80: 7 / 7."""
        size = max(floor, round(AUTHORS_SEGMENT_SIZE * height * width / AUTHORS_FRAME_PIXELS))
        return cls(size, size, "paper")

    def describe(self) -> str:
        return f"pred >= {self.min_pred_size} px, GT >= {self.min_gt_size} px"


@dataclass
class FrameComponents:
    """One frame's components: sIoU per kept GT component, PPV per kept predicted component."""

    siou: np.ndarray  # (n_gt,)
    ppv: np.ndarray  # (n_pred,)
    gt_sizes: np.ndarray  # (n_gt,) pixels
    pred_sizes: np.ndarray  # (n_pred,) pixels
    gt_ids: np.ndarray | None = None  # (n_gt,) id of each kept GT component in ``gt_labels``
    gt_labels: np.ndarray | None = None  # (H, W) int 8-connected GT components (0 = none)

    def sums(self) -> np.ndarray:
        """``(4,)`` sum of sIoU, GT components, sum of PPV, predicted components (a mean over
        the components of many frames is a ratio of these sums)."""
        return np.array([self.siou.sum(), len(self.siou), self.ppv.sum(), len(self.ppv)], np.float64)

    def tallies(self, thresholds: np.ndarray = SIOU_THRESHOLDS) -> np.ndarray:
        """``(3, T)`` TP / FN / FP counts of this frame at each sIoU threshold."""
        t = np.asarray(thresholds)[:, None]
        return np.stack([(self.siou[None] >= t).sum(1), (self.siou[None] < t).sum(1),
                         (self.ppv[None] < t).sum(1)]).astype(np.int64)


def frame_components(pred: np.ndarray, ood: np.ndarray, void: np.ndarray, weight: np.ndarray | None = None,
                     rules: SizeRules = SizeRules()) -> FrameComponents:
    """sIoU / PPV of one frame: ``pred`` ``(H, W)`` bool thresholded map, ``ood`` bool GT,
    ``void`` bool ignored pixels, ``weight`` per-pixel weights (None = 1; see module docstring)."""
    from scipy.ndimage import label as connected

    pred = np.asarray(pred, bool) & ~np.asarray(void, bool)
    gt = np.asarray(ood, bool) & ~np.asarray(void, bool)
    w = np.ones(gt.shape, np.float64) if weight is None else np.asarray(weight, np.float64)
    gt_ids, n_gt = connected(gt, structure=EIGHT_CONNECTED)
    pred_ids, n_pred = connected(pred, structure=EIGHT_CONNECTED)
    # minimum sizes (pixel counts in the whole frame, as SMIYC counts them)
    pred_px = np.bincount(pred_ids.ravel(), minlength=n_pred + 1)
    small_pred = pred_px < rules.min_pred_size
    small_pred[0] = True
    pred_ids = np.where(small_pred[pred_ids], 0, pred_ids)
    gt_px = np.bincount(gt_ids.ravel(), minlength=n_gt + 1)
    small_gt = gt_px < rules.min_gt_size
    small_gt[0] = False
    roi = ~np.asarray(void, bool) & ~small_gt[gt_ids]
    g, p, wr = gt_ids[roi], pred_ids[roi], w[roi]
    w_gt = np.bincount(g, weights=wr, minlength=n_gt + 1)
    w_pred = np.bincount(p, weights=wr, minlength=n_pred + 1)
    both = (g > 0) & (p > 0)
    pair_w = np.zeros((n_gt + 1, n_pred + 1))  # dense is fine: components per frame are few
    np.add.at(pair_w, (g[both], p[both]), wr[both])
    pair_n = np.zeros((n_gt + 1, n_pred + 1), np.int64)
    np.add.at(pair_n, (g[both], p[both]), 1)
    w_pred_on_gt = pair_w.sum(0)
    kept_gt = [i for i in range(1, n_gt + 1) if not small_gt[i] and gt_px[i] > 0]
    kept_pred = [k for k in range(1, n_pred + 1) if not small_pred[k]]
    siou = []
    for i in kept_gt:
        touching = pair_n[i] > 0
        inter = pair_w[i, touching].sum()
        elsewhere = (w_pred_on_gt[touching] - pair_w[i, touching]).sum()
        union = w_pred[touching].sum() + w_gt[i] - inter - elsewhere
        siou.append(inter / union if union > 0 else 0.0)
    ppv, pred_sizes = [], []
    for k in kept_pred:
        if w_pred[k] <= 0:  # only zero-weight (ignored) pixels left: neither TP nor FP
            continue
        ppv.append(w_pred_on_gt[k] / w_pred[k])
        pred_sizes.append(int(pred_px[k]))
    return FrameComponents(np.array(siou, np.float64), np.array(ppv, np.float64),
                           np.array([int(gt_px[i]) for i in kept_gt], np.int64), np.array(pred_sizes, np.int64),
                           np.array(kept_gt, np.int64), gt_ids)


@dataclass
class ComponentCounts:
    """TP / FN / FP per sIoU threshold summed over frames, plus sums for mean sIoU and PPV."""

    thresholds: np.ndarray = field(default_factory=lambda: SIOU_THRESHOLDS.copy())
    tp: np.ndarray = None
    fn: np.ndarray = None
    fp: np.ndarray = None
    siou_sum: float = 0.0
    n_gt: int = 0
    ppv_sum: float = 0.0
    n_pred: int = 0

    def __post_init__(self):
        n = len(self.thresholds)
        for name in ("tp", "fn", "fp"):
            if getattr(self, name) is None:
                setattr(self, name, np.zeros(n, np.int64))

    def update(self, frame: FrameComponents) -> None:
        tp, fn, fp = frame.tallies(self.thresholds)
        self.tp += tp
        self.fn += fn
        self.fp += fp
        self.siou_sum += float(frame.siou.sum())
        self.n_gt += len(frame.siou)
        self.ppv_sum += float(frame.ppv.sum())
        self.n_pred += len(frame.ppv)

    def merge(self, other: ComponentCounts) -> ComponentCounts:
        self.tp += other.tp
        self.fn += other.fn
        self.fp += other.fp
        self.siou_sum += other.siou_sum
        self.n_gt += other.n_gt
        self.ppv_sum += other.ppv_sum
        self.n_pred += other.n_pred
        return self

    def f1_per_threshold(self) -> np.ndarray:
        denom = 2 * self.tp + self.fn + self.fp
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(denom > 0, 2 * self.tp / np.maximum(denom, 1), np.nan)

    def f1_star(self) -> float:
        f1 = self.f1_per_threshold()
        return float(np.mean(f1)) if np.all(np.isfinite(f1)) else float("nan")

    def summary(self) -> dict[str, float]:
        f1 = self.f1_per_threshold()
        return {"f1_star": self.f1_star(), "f1_25": float(f1[0]), "f1_50": float(f1[len(f1) // 2]),
                "f1_75": float(f1[-1]),
                "siou_gt": self.siou_sum / self.n_gt if self.n_gt else float("nan"),
                "ppv": self.ppv_sum / self.n_pred if self.n_pred else float("nan"),
                "n_gt_components": self.n_gt, "n_pred_components": self.n_pred,
                "tp_mean": float(self.tp.mean()), "fn_mean": float(self.fn.mean()), "fp_mean": float(self.fp.mean())}


def f1_star(frames, rules: SizeRules = SizeRules()) -> float:
    """F1* of ``frames``: iterable of ``(pred, ood, void, weight)`` per frame (weight may be None)."""
    counts = ComponentCounts()
    for pred, ood, void, weight in frames:
        counts.update(frame_components(pred, ood, void, weight, rules))
    return counts.f1_star()


__all__ = ["SIOU_THRESHOLDS", "MIN_COMPONENT_FLOOR", "SizeRules", "ComponentCounts", "FrameComponents",
           "frame_components", "f1_star"]
