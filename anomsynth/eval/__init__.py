"""Evaluation: metrics (pixel AUC-PR, best pixel F1, SMIYC F1* under SMIYC's and the paper's size
rules; the authors' own definitions in :mod:`~anomsynth.eval.authors`), 95% bootstrap intervals
over images and paired comparisons (:mod:`~anomsynth.eval.bootstrap`), failure attribution
(:mod:`~anomsynth.eval.attribution`), baselines (GMM, nearest neighbour, normalizing flow), the
methods of Table I, a resumable runner that scales out with Ray, and the report (markdown table,
JSON, PR curves). ``python -m anomsynth eval`` drives it."""

from anomsynth.eval.bootstrap import intervals_separate, paired_difference
from anomsynth.eval.metrics import (
    ComponentCounts,
    PixelHistogram,
    SizeRules,
    average_precision,
    best_f1,
    class_weights,
    f1_star,
    frame_components,
    pr_auc_trapezoid,
)

__all__ = ["ComponentCounts", "PixelHistogram", "SizeRules", "average_precision", "best_f1", "class_weights",
           "f1_star", "frame_components", "intervals_separate", "paired_difference", "pr_auc_trapezoid"]
