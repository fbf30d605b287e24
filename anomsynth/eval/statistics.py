"""All figures of one method over the evaluated images, with bootstrap intervals.

Two streaming passes over the cached maps (each map is loaded, used and dropped; memory is flat in
the number of images up to the small per-image statistics of :mod:`anomsynth.eval.bootstrap`),
each figure a small class with ``add(frame)`` per image and its summary and bootstrap samples:

1. :class:`PixelFigures`: weighted and unweighted :class:`~anomsynth.eval.metrics.PixelHistogram`
   (65,536 bins) over the method's score range in this run -> AP, trapezoid AUC-PR, AUROC, FPR95,
   best pixel F1 and its threshold; per image the same mass in 1,024 bins for the bootstrap.
   :class:`AuthorsFigures` (``--metric-variant authors``) adds the soft-label masses of
   :mod:`anomsynth.eval.authors`.
2. :class:`ComponentFigures`: the maps thresholded at the best-pixel-F1 threshold -> component
   tallies per image under both size rules (``smiyc`` and ``paper``) -> F1*, F1 at sIoU 0.25 /
   0.5 / 0.75, mean sIoU and PPV; :class:`CalibratedFigures`: pixel precision / recall / F1, the
   ID pixels' false-positive rate and F1* at a threshold fixed beforehand on ID images (the
   model's operating point); the authors' segment tallies; failure attribution
   (:mod:`anomsynth.eval.attribution`) for the method named in ``attribution_for``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from anomsynth.eval import authors as A
from anomsynth.eval import bootstrap as B
from anomsynth.eval.methods import Method
from anomsynth.eval.metrics import ComponentCounts, PixelHistogram, SizeRules, frame_components, pixel_weights

CURVE_POINTS = 200
KINDS = ("weighted", "unweighted")
PIXEL_INTERVALS = ("ap", "auc_trapz", "auroc", "fpr95")
COMPONENT_INTERVALS = ("f1_star", "f1_25", "f1_50", "f1_75", "siou_gt", "ppv")
CALIBRATED_INTERVALS = ("precision", "recall", "f1", "id_fpr", "f1_star")


@dataclass
class Frame:
    """One evaluated image: its map ``(H, W)`` float32, label ``(H, W)`` int, OOD and void masks."""

    index: int
    name: str
    anomaly: np.ndarray
    label: np.ndarray
    ood: np.ndarray
    void: np.ndarray

    def weights(self, table: np.ndarray | None) -> np.ndarray:
        """``(H, W)`` pixel weights: class-frequency ``table`` (None: 1), OOD 1, void 0."""
        return pixel_weights(self.label, table, self.ood, self.void)


def frames(method: Method, names: list[str], cache, source):
    """The cached maps of ``method`` over ``names``, one :class:`Frame` at a time."""
    for i, name in enumerate(names):
        anomaly, _ = cache.load_map(method, name)
        label = cache.load_label(name)
        ood, void = source.masks(label)
        yield Frame(i, name, anomaly, label, ood, void)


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


def _kind_tables(weight_table: np.ndarray):
    return zip(KINDS, (weight_table, None))


class PixelFigures:
    """Pass 1, pixel level, per kind: the fine histogram (point estimates) and each image's coarse
    OOD / ID mass ``(n, 2, COARSE_BINS)`` (bootstrap)."""

    def __init__(self, lo: float, hi: float, bins: int, n: int, weight_table: np.ndarray):
        self.table = weight_table
        self.fine = {k: PixelHistogram(lo, hi, bins) for k in KINDS}
        self.coarse = PixelHistogram(lo, hi, B.COARSE_BINS)
        self.per_image = {k: np.zeros((n, 2, B.COARSE_BINS)) for k in KINDS}

    def add(self, f: Frame) -> None:
        for kind, table in _kind_tables(self.table):
            w = f.weights(table)
            self.fine[kind].update(f.anomaly, f.ood, w)
            self.per_image[kind][f.index, 0] = _mass(self.coarse, f.anomaly, w, f.ood)
            self.per_image[kind][f.index, 1] = _mass(self.coarse, f.anomaly, w, ~f.ood)

    def summary(self, kind: str) -> dict:
        return self.fine[kind].summary()

    def samples(self, counts: np.ndarray) -> dict[str, np.ndarray]:
        out = {}
        for kind in KINDS:
            pooled = B.pooled(counts, self.per_image[kind]) if len(counts) else np.zeros((0, 2, B.COARSE_BINS))
            pos, neg = pooled[:, 0], pooled[:, 1]
            out[f"{kind}.ap"] = B.average_precision_binned(pos, neg)
            out[f"{kind}.auc_trapz"] = B.auc_trapezoid_binned(pos, neg)
            out[f"{kind}.auroc"] = B.auroc_binned(pos, neg)
            out[f"{kind}.fpr95"] = B.fpr_at_tpr_binned(pos, neg, 0.95)
        return out


class ComponentFigures:
    """Component level under each size rule, per kind, for binary maps ``predict[kind](frame)``
    (a kind whose ``predict`` is None is skipped): summed counts (point estimates), each image's
    TP / FN / FP tallies ``(n, 3, T)`` and sIoU / PPV sums ``(n, 4)`` (bootstrap)."""

    def __init__(self, n: int, rule_sets: dict[str, SizeRules], weight_table: np.ndarray, predict: dict):
        self.rule_sets, self.table, self.predict = rule_sets, weight_table, predict
        self.counts = {(k, r): ComponentCounts() for k in KINDS for r in rule_sets}
        t = len(next(iter(self.counts.values())).thresholds)
        self.tallies = {key: np.zeros((n, 3, t), np.int64) for key in self.counts}
        self.sums = {key: np.zeros((n, 4)) for key in self.counts}

    def add(self, f: Frame) -> None:
        for kind, table in _kind_tables(self.table):
            if self.predict.get(kind) is None:
                continue
            pred = self.predict[kind](f.anomaly)
            weight = f.weights(table) if table is not None else None
            for r, rule in self.rule_sets.items():
                frame = frame_components(pred, f.ood, f.void, weight, rule)
                self.counts[kind, r].update(frame)
                self.tallies[kind, r][f.index] = frame.tallies(self.counts[kind, r].thresholds)
                self.sums[kind, r][f.index] = frame.sums()

    def summary(self, kind: str, rule: str) -> dict:
        return self.counts[kind, rule].summary()

    def samples(self, counts: np.ndarray, kind: str, rule: str) -> dict[str, np.ndarray]:
        """Per-resample F1*, F1 at 0.25 / 0.5 / 0.75, mean sIoU and PPV (``(B,)`` each)."""
        if not len(counts):
            return {key: np.zeros(0) for key in COMPONENT_INTERVALS}
        f1 = B.f1_per_threshold_from_tallies(B.pooled(counts, self.tallies[kind, rule]))
        sums = B.pooled(counts, self.sums[kind, rule])
        t = f1.shape[-1]
        return {"f1_star": f1.mean(-1), "f1_25": f1[:, 0], "f1_50": f1[:, t // 2], "f1_75": f1[:, -1],
                "siou_gt": B.ratio_of_sums(sums[:, 0], sums[:, 1]), "ppv": B.ratio_of_sums(sums[:, 2], sums[:, 3])}


class CalibratedFigures:
    """Figures at a threshold fixed beforehand (the model's operating point on ID images): pixels
    scoring above ``threshold`` are predicted anomalous. Per kind and image the TP / FP / FN mass
    and the ID mass ``(n, 4)``; components under the SMIYC rule."""

    def __init__(self, threshold: float, fpr: float, n: int, rules: SizeRules, weight_table: np.ndarray):
        self.threshold, self.fpr, self.table = float(threshold), float(fpr), weight_table
        self.mass = {k: np.zeros((n, 4)) for k in KINDS}
        above = {k: self.predicted for k in KINDS}
        self.components = ComponentFigures(n, {"smiyc": rules}, weight_table, above)

    def predicted(self, anomaly: np.ndarray) -> np.ndarray:
        return np.asarray(anomaly) > self.threshold

    def add(self, f: Frame) -> None:
        pred = self.predicted(f.anomaly)
        for kind, table in _kind_tables(self.table):
            w = f.weights(table)
            self.mass[kind][f.index] = [w[pred & f.ood].sum(), w[pred & ~f.ood].sum(), w[~pred & f.ood].sum(),
                                        w[~f.ood].sum()]
        self.components.add(f)

    @staticmethod
    def _figures(mass: np.ndarray) -> dict[str, np.ndarray]:
        """``(..., 4)`` TP / FP / FN / ID mass -> precision, recall, F1, ID false-positive rate."""
        tp, fp, fn, id_mass = (mass[..., k] for k in range(4))
        return {"precision": B.ratio_of_sums(tp, tp + fp), "recall": B.ratio_of_sums(tp, tp + fn),
                "f1": B.ratio_of_sums(2 * tp, 2 * tp + fp + fn), "id_fpr": B.ratio_of_sums(fp, id_mass)}

    def summary(self, kind: str, counts: np.ndarray) -> tuple[dict, dict[str, np.ndarray]]:
        """(the figures of results.json's ``calibrated`` block, their per-resample values)."""
        point = {k: float(v) for k, v in self._figures(self.mass[kind].sum(0)).items()}
        components = self.components.summary(kind, "smiyc")
        figures = {"threshold": self.threshold, "fpr_target": self.fpr, **point, "f1_star": components["f1_star"],
                   "siou_gt": components["siou_gt"], "ppv": components["ppv"]}
        samples = {}
        if len(counts):
            samples = self._figures(B.pooled(counts, self.mass[kind]))
            samples["f1_star"] = self.components.samples(counts, kind, "smiyc")["f1_star"]
        figures["ci95"] = {k: B.interval(samples[k]) for k in CALIBRATED_INTERVALS} if samples else None
        return figures, samples


class AuthorsFigures:
    """``--metric-variant authors``: the soft-label masses of the map and of a perfect map (pass 1),
    the label segments' tallies (pass 2), :mod:`anomsynth.eval.authors`."""

    def __init__(self, soft_table: np.ndarray, bins: int, n: int, hi: float, void_ids):
        self.soft_table, self.hi, self.void_ids = soft_table, hi, void_ids
        self.unit = PixelHistogram(0.0, 1.0, bins)
        self.unit_coarse = PixelHistogram(0.0, 1.0, B.COARSE_BINS)
        self.fine = {"map": np.zeros((2, bins)), "perfect": np.zeros((2, bins))}
        self.image = {"map": np.zeros((n, 2, B.COARSE_BINS)), "perfect": np.zeros((n, 2, B.COARSE_BINS))}
        self.segment_size = None  # set by start_segments
        self.segment_tallies = np.zeros((n, 4, len(A.SEGMENT_THRESHOLDS)))

    def add_pixels(self, f: Frame, pixels: PixelFigures) -> None:
        soft, keep = self.soft_table[f.label], ~f.void
        ones = np.ones_like(soft)
        for key, scores in (("map", f.anomaly), ("perfect", soft)):
            h_fine, h_coarse = (pixels.fine["weighted"], pixels.coarse) if key == "map" else (self.unit,
                                                                                              self.unit_coarse)
            self.fine[key] += [_mass(h_fine, scores, soft, keep), _mass(h_fine, scores, ones, keep)]
            self.image[key][f.index] = [_mass(h_coarse, scores, soft, keep), _mass(h_coarse, scores, ones, keep)]

    def start_segments(self, shape: tuple[int, int]) -> None:
        """Pass 2 begins: the authors' segment size at the maps' size ``(H, W)``."""
        self.segment_size = A.segment_size(*shape)

    def add_segments(self, f: Frame) -> None:
        normalised = f.anomaly / self.hi if self.hi > 0 else f.anomaly
        self.segment_tallies[f.index] = A.segment_tallies(A.label_segments(f.label, self.segment_size, self.void_ids),
                                                          normalised, self.soft_table[f.label])

    def summary(self, counts: np.ndarray, samples: dict) -> dict:
        area = float(A.auprc_binned(*self.fine["map"]))
        perfect = float(A.auprc_binned(*self.fine["perfect"]))
        f1, best = A.segment_f1(self.segment_tallies.sum(0))
        figures = {"auc_pr": area, "auc_pr_perfect": perfect,
                   "auc_pr_norm": area / perfect if perfect > 0 else float("nan"), "segment_f1": float(f1),
                   "segment_threshold": float(A.SEGMENT_THRESHOLDS[int(best)]),
                   "segment_size": int(self.segment_size), "ci95": None}
        if len(counts):
            pooled_map, pooled_perfect = B.pooled(counts, self.image["map"]), B.pooled(counts, self.image["perfect"])
            samples["authors.auc_pr"] = A.auprc_binned(pooled_map[:, 0], pooled_map[:, 1])
            with np.errstate(invalid="ignore", divide="ignore"):
                samples["authors.auc_pr_norm"] = samples["authors.auc_pr"] / A.auprc_binned(pooled_perfect[:, 0],
                                                                                            pooled_perfect[:, 1])
            samples["authors.segment_f1"] = A.segment_f1(B.pooled(counts, self.segment_tallies))[0]
            figures["ci95"] = {k: B.interval(samples[f"authors.{k}"]) for k in ("auc_pr", "auc_pr_norm", "segment_f1")}
        return figures


def _best_f1_predictor(pixels: PixelFigures, kind: str):
    """The map thresholded at ``kind``'s best-pixel-F1 bin, or None when it has no threshold."""
    summary = pixels.summary(kind)
    if not math.isfinite(summary["best_f1_threshold"]):
        return None
    return lambda anomaly, h=pixels.fine[kind], k=summary["best_f1_bin"]: h.bin_index(anomaly) >= k


def _kind_row(kind: str, pixels: PixelFigures, components: ComponentFigures,
              calibrated: dict[str, CalibratedFigures] | None, counts: np.ndarray, samples: dict) -> dict:
    """results.json's ``weighted`` / ``unweighted`` block of one method; fills ``samples``."""
    for key, values in components.samples(counts, kind, "smiyc").items():
        samples[f"{kind}.{key}"] = values
    samples[f"{kind}.f1_star_paper"] = components.samples(counts, kind, "paper")["f1_star"]
    summary = {**pixels.summary(kind), **components.summary(kind, "smiyc")}
    summary["f1_star_paper"] = components.counts[kind, "paper"].f1_star()
    summary["paper_rules"] = components.summary(kind, "paper")
    keys = ("ap", "auc_trapz", "f1_star", "f1_star_paper") + PIXEL_INTERVALS[2:] + COMPONENT_INTERVALS[1:]
    summary["ci95"] = {key: B.interval(samples[f"{kind}.{key}"]) for key in keys} if len(counts) else None
    summary["curve"] = thin_curve(pixels.fine[kind])
    summary["calibrated"] = None
    if calibrated:
        summary["calibrated"] = {}
        for rate, figures in calibrated.items():
            summary["calibrated"][rate], calibrated_samples = figures.summary(kind, counts)
            samples.update({f"{kind}.calibrated.{rate}.{k}": v for k, v in calibrated_samples.items()})
    return summary


def _identity(method: Method, n: int, score_range: list[float], bins: int, rule_sets: dict) -> dict:
    """The descriptive head of a results.json row: the method, its paper figures, the run's sizes."""
    paper = dict(zip(("rugd_auc_pr", "rugd_f1_star", "rellis_auc_pr", "rellis_f1_star"), method.paper)) \
        if method.paper else None
    return {"method": method.name, "label": method.label, "group": method.group, "paper_row": method.paper_row,
            "paper": paper, "n_images": n, "score_range": score_range, "bins": bins,
            "size_rules": {r: {"min_pred_size": s.min_pred_size, "min_gt_size": s.min_gt_size}
                           for r, s in rule_sets.items()}}


def evaluate_method(method: Method, names: list[str], cache, source, weight_table: np.ndarray, bins: int,
                    rules: SizeRules | None, counts: np.ndarray, soft_table: np.ndarray | None = None,
                    attribution=None, calibrated: dict[str, float] | None = None) -> dict:
    """All figures of ``method`` over the images ``names``. ``counts`` ``(B, n)`` bootstrap draws
    (shared by all methods of a run; B may be 0); ``soft_table`` the authors' soft labels per
    class (None: no authors' figures); ``attribution`` a callable ``(name, anomaly, label,
    threshold, rules, weight) -> None`` run on every image in pass 2, or None; ``calibrated``
    the model's operating point, ``{rate: threshold}`` (rates as ``"0.01"``: ID pixel
    false-positive rates), or None (a map on another scale). Returns the row of results.json;
    ``row["_samples"]`` the per-resample values."""
    metas = [cache.load_meta(method, name) for name in names]
    lo, hi = min(m["min"] for m in metas), max(m["max"] for m in metas)
    n = len(names)
    pixels = PixelFigures(lo, hi, bins, n, weight_table)
    authors = None if soft_table is None else AuthorsFigures(soft_table, bins, n, hi, source.void_ids)
    shape = None
    for f in frames(method, names, cache, source):
        pixels.add(f)
        if authors is not None:
            authors.add_pixels(f, pixels)
        shape = f.anomaly.shape
    if authors is not None:
        authors.start_segments(shape)
    rule_sets = {"smiyc": rules or SizeRules.scaled(*shape), "paper": SizeRules.paper(*shape)}
    components = ComponentFigures(n, rule_sets, weight_table, {k: _best_f1_predictor(pixels, k) for k in KINDS})
    at_threshold = {rate: CalibratedFigures(threshold, float(rate), n, rule_sets["smiyc"], weight_table)
                    for rate, threshold in (calibrated or {}).items()}
    best = pixels.summary("weighted")["best_f1_threshold"]
    for f in frames(method, names, cache, source):
        components.add(f)
        for figures in at_threshold.values():
            figures.add(f)
        if authors is not None:
            authors.add_segments(f)
        if attribution is not None and math.isfinite(best):
            attribution(f.name, f.anomaly, f.label, best, rule_sets["smiyc"], f.weights(weight_table))
    samples = pixels.samples(counts)
    row = {**_identity(method, n, [lo, hi], bins, rule_sets),
           **{kind: _kind_row(kind, pixels, components, at_threshold, counts, samples) for kind in KINDS},
           "seconds_per_image": _seconds(metas)}
    if authors is not None:
        row["authors"] = authors.summary(counts, samples)
    row["_samples"] = samples
    return row


def _seconds(metas: list[dict]) -> dict:
    edit_s = {}
    for m in metas:
        if m.get("edit_key") and math.isfinite(m.get("edit_s", float("nan"))) and m["edit_s"] > 0:
            edit_s.setdefault(m["edit_key"], []).append(m["edit_s"])
    edit_mean = float(np.mean(next(iter(edit_s.values())))) if edit_s else 0.0
    analysis_mean = float(np.mean([m["analysis_s"] for m in metas]))
    return {"edit": edit_mean, "analysis": analysis_mean, "total": edit_mean + analysis_mean}


__all__ = ["evaluate_method", "thin_curve", "frames", "Frame", "PixelFigures", "ComponentFigures",
           "CalibratedFigures", "AuthorsFigures", "KINDS"]
