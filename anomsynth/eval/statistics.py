"""All figures of one method over the evaluated images, with bootstrap intervals.

Two streaming passes over the cached maps (each map is loaded, used and dropped; memory is flat in
the number of images up to the small per-image statistics of :mod:`anomsynth.eval.bootstrap`):

1. weighted and unweighted :class:`~anomsynth.eval.metrics.PixelHistogram` (65,536 bins) over the
   method's score range in this run -> AP, trapezoid AUC-PR, best pixel F1 and its threshold; per
   image the same mass in 1,024 bins for the bootstrap (and, for ``--metric-variant authors``, the
   soft-label mass and pixel count of :mod:`anomsynth.eval.authors`).
2. the maps thresholded at the best-pixel-F1 threshold -> component tallies per image under both
   size rules (``smiyc`` and ``paper``) -> F1*; the authors' segment tallies; failure attribution
   (:mod:`anomsynth.eval.attribution`) for the method named in ``attribution_for``.
"""

from __future__ import annotations

import math

import numpy as np

from anomsynth.eval import authors as A
from anomsynth.eval import bootstrap as B
from anomsynth.eval.methods import Method
from anomsynth.eval.metrics import ComponentCounts, PixelHistogram, SizeRules, frame_components, pixel_weights

CURVE_POINTS = 200
KINDS = ("weighted", "unweighted")


def thin_curve(hist: PixelHistogram, points: int = CURVE_POINTS) -> dict:
    c = hist.curve()
    n = len(c["recall"])
    if n == 0:
        return {"recall": [], "precision": [], "threshold": []}
    index = np.unique(np.round(np.linspace(0, n - 1, min(points, n))).astype(int))
    return {k: [float(v) for v in c[k][index]] for k in ("recall", "precision", "threshold")}


def _mass(hist: PixelHistogram, scores, values, keep) -> np.ndarray:
    """Sum of ``values`` per bin of ``hist`` over the pixels ``keep``."""
    k = hist.bin_index(scores)[keep]
    return np.bincount(k, weights=np.asarray(values, np.float64)[keep], minlength=hist.bins)


def evaluate_method(method: Method, names: list[str], cache, source, weight_table: np.ndarray, bins: int,
                    rules: SizeRules | None, counts: np.ndarray, soft_table: np.ndarray | None = None,
                    attribution=None) -> dict:
    """All figures of ``method`` over the images ``names``. ``counts`` ``(B, n)`` bootstrap draws
    (shared by all methods of a run; B may be 0); ``soft_table`` the authors' soft labels per
    class (None: no authors' figures); ``attribution`` a callable ``(name, anomaly, label,
    threshold, rules, weight) -> None`` run on every image in pass 2, or None.
    Returns the row of results.json; ``row["_samples"]`` holds the per-resample values."""
    metas = [cache.load_meta(method, name) for name in names]
    lo, hi = min(m["min"] for m in metas), max(m["max"] for m in metas)
    n = len(names)
    fine = {k: PixelHistogram(lo, hi, bins) for k in KINDS}
    coarse = PixelHistogram(lo, hi, B.COARSE_BINS)
    per_image = {k: np.zeros((n, 2, B.COARSE_BINS)) for k in KINDS}
    if soft_table is not None:
        unit = PixelHistogram(0.0, 1.0, bins)
        unit_coarse = PixelHistogram(0.0, 1.0, B.COARSE_BINS)
        soft_fine = {"map": np.zeros((2, bins)), "perfect": np.zeros((2, bins))}
        soft_image = {"map": np.zeros((n, 2, B.COARSE_BINS)), "perfect": np.zeros((n, 2, B.COARSE_BINS))}
    shape = None
    for i, name in enumerate(names):
        anomaly, _ = cache.load_map(method, name)
        label = cache.load_label(name)
        ood, void = source.masks(label)
        keep = ~void
        for kind, table in zip(KINDS, (weight_table, None)):
            w = pixel_weights(label, table, ood, void)
            fine[kind].update(anomaly, ood, w)
            per_image[kind][i, 0] = _mass(coarse, anomaly, w, ood)
            per_image[kind][i, 1] = _mass(coarse, anomaly, w, ~ood)
        if soft_table is not None:
            soft = soft_table[label]
            for key, scores in (("map", anomaly), ("perfect", soft)):
                h_fine, h_coarse = (fine["weighted"], coarse) if key == "map" else (unit, unit_coarse)
                soft_fine[key] += [_mass(h_fine, scores, soft, keep), _mass(h_fine, scores, np.ones_like(soft), keep)]
                soft_image[key][i] = [
                    _mass(h_coarse, scores, soft, keep),
                    _mass(h_coarse, scores, np.ones_like(soft), keep),
                ]
        shape = anomaly.shape
    rule_sets = {"smiyc": rules or SizeRules.scaled(*shape), "paper": SizeRules.paper(*shape)}
    pixel = {k: fine[k].summary() for k in KINDS}
    components = {(k, r): ComponentCounts() for k in KINDS for r in rule_sets}
    tallies = {(k, r): np.zeros((n, 3, len(components[k, r].thresholds)), np.int64) for k in KINDS for r in rule_sets}
    segment_size = A.segment_size(*shape)
    segment_tallies = np.zeros((n, 4, len(A.SEGMENT_THRESHOLDS)))
    for i, name in enumerate(names):
        anomaly, _ = cache.load_map(method, name)
        label = cache.load_label(name)
        ood, void = source.masks(label)
        for kind, table in zip(KINDS, (weight_table, None)):
            if not math.isfinite(pixel[kind]["best_f1_threshold"]):
                continue
            pred = fine[kind].bin_index(anomaly) >= pixel[kind]["best_f1_bin"]
            weight = pixel_weights(label, table, ood, void) if table is not None else None
            for r, rule in rule_sets.items():
                frame = frame_components(pred, ood, void, weight, rule)
                components[kind, r].update(frame)
                tallies[kind, r][i] = frame.tallies(components[kind, r].thresholds)
        if soft_table is not None:
            normalised = anomaly / hi if hi > 0 else anomaly
            segment_tallies[i] = A.segment_tallies(A.label_segments(label, segment_size, source.void_ids),
                                                   normalised, soft_table[label])
        if attribution is not None and math.isfinite(pixel["weighted"]["best_f1_threshold"]):
            attribution(name, anomaly, label, pixel["weighted"]["best_f1_threshold"], rule_sets["smiyc"],
                        pixel_weights(label, weight_table, ood, void))
    samples, row_kinds = {}, {}
    for kind in KINDS:
        pooled = B.pooled(counts, per_image[kind]) if len(counts) else np.zeros((0, 2, B.COARSE_BINS))
        samples[f"{kind}.ap"] = B.average_precision_binned(pooled[:, 0], pooled[:, 1])
        samples[f"{kind}.auc_trapz"] = B.auc_trapezoid_binned(pooled[:, 0], pooled[:, 1])
        for r, key in (("smiyc", "f1_star"), ("paper", "f1_star_paper")):
            samples[f"{kind}.{key}"] = B.f1_star_from_tallies(B.pooled(counts, tallies[kind, r])) if len(counts) \
                else np.zeros(0)
        summary = {**pixel[kind], **components[kind, "smiyc"].summary()}
        summary["f1_star_paper"] = components[kind, "paper"].f1_star()
        summary["paper_rules"] = components[kind, "paper"].summary()
        summary["ci95"] = {key: B.interval(samples[f"{kind}.{key}"]) for key in
                           ("ap", "auc_trapz", "f1_star", "f1_star_paper")} if len(counts) else None
        summary["curve"] = thin_curve(fine[kind])
        row_kinds[kind] = summary
    row = {
        "method": method.name,
        "label": method.label,
        "group": method.group,
        "paper_row": method.paper_row,
        "paper": dict(zip(("rugd_auc_pr", "rugd_f1_star", "rellis_auc_pr", "rellis_f1_star"), method.paper))
        if method.paper
        else None,
        "n_images": n,
        "score_range": [lo, hi],
        "bins": bins,
        "size_rules": {
            r: {"min_pred_size": s.min_pred_size, "min_gt_size": s.min_gt_size} for r, s in rule_sets.items()
        },
        **row_kinds,
        "seconds_per_image": _seconds(metas),
    }
    if soft_table is not None:
        row["authors"] = _authors_figures(soft_fine, soft_image, segment_tallies, segment_size, counts, samples)
    row["_samples"] = samples
    return row


def _authors_figures(soft_fine, soft_image, segment_tallies, segment_size, counts, samples) -> dict:
    area = float(A.auprc_binned(*soft_fine["map"]))
    perfect = float(A.auprc_binned(*soft_fine["perfect"]))
    f1, best = A.segment_f1(segment_tallies.sum(0))
    figures = {
        "auc_pr": area,
        "auc_pr_perfect": perfect,
        "auc_pr_norm": area / perfect if perfect > 0 else float("nan"),
        "segment_f1": float(f1),
        "segment_threshold": float(A.SEGMENT_THRESHOLDS[int(best)]),
        "segment_size": int(segment_size),
        "ci95": None,
    }
    if len(counts):
        pooled_map, pooled_perfect = B.pooled(counts, soft_image["map"]), B.pooled(counts, soft_image["perfect"])
        samples["authors.auc_pr"] = A.auprc_binned(pooled_map[:, 0], pooled_map[:, 1])
        with np.errstate(invalid="ignore", divide="ignore"):
            samples["authors.auc_pr_norm"] = samples["authors.auc_pr"] / A.auprc_binned(pooled_perfect[:, 0],
                                                                                        pooled_perfect[:, 1])
        samples["authors.segment_f1"] = A.segment_f1(B.pooled(counts, segment_tallies))[0]
        figures["ci95"] = {k: B.interval(samples[f"authors.{k}"]) for k in ("auc_pr", "auc_pr_norm", "segment_f1")}
    return figures


def _seconds(metas: list[dict]) -> dict:
    edit_s = {}
    for m in metas:
        if m.get("edit_key") and math.isfinite(m.get("edit_s", float("nan"))) and m["edit_s"] > 0:
            edit_s.setdefault(m["edit_key"], []).append(m["edit_s"])
    edit_mean = float(np.mean(next(iter(edit_s.values())))) if edit_s else 0.0
    analysis_mean = float(np.mean([m["analysis_s"] for m in metas]))
    return {"edit": edit_mean, "analysis": analysis_mean, "total": edit_mean + analysis_mean}


__all__ = ["evaluate_method", "thin_curve", "KINDS"]
