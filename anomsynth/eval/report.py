"""Aggregate cached maps into Table I: streaming metrics per method, markdown, JSON, PR curves.

Per method, two passes over the cached maps (each map is loaded, used and dropped, so memory is
flat in the number of images): (1) weighted and unweighted :class:`PixelHistogram` over the
method's global score range (from the per-image min/max kept with every map) -> AP, trapezoid
AUC-PR, best pixel F1 and its threshold; (2) the maps thresholded at that threshold ->
:class:`ComponentCounts` -> F1*. Weighted figures use the class-frequency weights of
:mod:`anomsynth.eval.metrics`; the table leads with weighted AP.
"""

from __future__ import annotations

import json
import math
import platform
import time
from pathlib import Path

import numpy as np

from anomsynth.eval.methods import Method
from anomsynth.eval.metrics import (ComponentCounts, PixelHistogram, SizeRules, class_weights, frame_components,
                                    pixel_weights)

CURVE_POINTS = 200


def _thin_curve(hist: PixelHistogram, points: int = CURVE_POINTS) -> dict:
    c = hist.curve()
    n = len(c["recall"])
    if n == 0:
        return {"recall": [], "precision": [], "threshold": []}
    index = np.unique(np.round(np.linspace(0, n - 1, min(points, n))).astype(int))
    return {k: [float(v) for v in c[k][index]] for k in ("recall", "precision", "threshold")}


def evaluate_method(method: Method, names: list[str], cache, source, weight_table: np.ndarray, bins: int,
                    rules: SizeRules | None) -> dict:
    """All figures of one method over the images ``names`` (maps and labels from ``cache``)."""
    metas = [cache.load_meta(method, name) for name in names]
    lo = min(m["min"] for m in metas)
    hi = max(m["max"] for m in metas)
    weighted, plain = PixelHistogram(lo, hi, bins), PixelHistogram(lo, hi, bins)
    shape = None
    for name in names:
        anomaly, _ = cache.load_map(method, name)
        label = cache.load_label(name)
        ood, void = source.masks(label)
        weighted.update(anomaly, ood, pixel_weights(label, weight_table, ood, void))
        plain.update(anomaly, ood, pixel_weights(label, None, ood, void))
        shape = anomaly.shape
    rules = rules or SizeRules.scaled(*shape)
    pixel_w, pixel_u = weighted.summary(), plain.summary()
    comp_w, comp_u = ComponentCounts(), ComponentCounts()
    for name in names:
        anomaly, _ = cache.load_map(method, name)
        label = cache.load_label(name)
        ood, void = source.masks(label)
        if math.isfinite(pixel_w["best_f1_threshold"]):
            pred = weighted.bin_index(anomaly) >= pixel_w["best_f1_bin"]
            comp_w.update(frame_components(pred, ood, void, pixel_weights(label, weight_table, ood, void), rules))
        if math.isfinite(pixel_u["best_f1_threshold"]):
            pred = plain.bin_index(anomaly) >= pixel_u["best_f1_bin"]
            comp_u.update(frame_components(pred, ood, void, None, rules))
    edit_s = {}
    for m in metas:
        if m.get("edit_key") and math.isfinite(m.get("edit_s", float("nan"))) and m["edit_s"] > 0:
            edit_s.setdefault(m["edit_key"], []).append(m["edit_s"])
    edit_mean = float(np.mean(next(iter(edit_s.values())))) if edit_s else 0.0
    analysis_mean = float(np.mean([m["analysis_s"] for m in metas]))
    return {
        "method": method.name, "label": method.label, "group": method.group, "paper_row": method.paper_row,
        "paper": dict(zip(("rugd_auc_pr", "rugd_f1_star", "rellis_auc_pr", "rellis_f1_star"), method.paper))
        if method.paper else None,
        "n_images": len(names), "score_range": [lo, hi], "bins": bins,
        "size_rules": {"min_pred_size": rules.min_pred_size, "min_gt_size": rules.min_gt_size},
        "weighted": {**pixel_w, **comp_w.summary(), "curve": _thin_curve(weighted)},
        "unweighted": {**pixel_u, **comp_u.summary(), "curve": _thin_curve(plain)},
        "seconds_per_image": {"edit": edit_mean, "analysis": analysis_mean, "total": edit_mean + analysis_mean},
    }


def _fmt(value, digits: int = 3) -> str:
    return "–" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def markdown_table(results: dict) -> str:
    rows = results["methods"]
    lines = [
        f"Dataset: {results['dataset']} ({results['subset']}), {results['n_images']} images, model `{results['model']}`; "
        f"AUC-PR = average precision (scikit-learn), class-frequency weighted; F1* = SegmentMeIfYouCan component F1 "
        f"(min sizes: pred {rows[0]['size_rules']['min_pred_size']} px, GT {rows[0]['size_rules']['min_gt_size']} px)."
        if rows else "", "",
        "| # | Method | AUC-PR | F1* | AUC-PR (trapz) | best pixel F1 | AUC-PR unweighted | F1* unweighted | s/img "
        "| paper RUGD AUC-PR / F1* |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for k, r in enumerate(rows, 1):
        w, u = r["weighted"], r["unweighted"]
        paper = f"{r['paper']['rugd_auc_pr']:.3f} / {r['paper']['rugd_f1_star']:.3f}" if r["paper"] else "–"
        lines.append(f"| {k} | {r['label']} (`{r['method']}`) | {_fmt(w['ap'])} | {_fmt(w['f1_star'])} | "
                     f"{_fmt(w['auc_trapz'])} | {_fmt(w['best_pixel_f1'])} | {_fmt(u['ap'])} | {_fmt(u['f1_star'])} | "
                     f"{r['seconds_per_image']['total']:.2f} | {paper} |")
    return "\n".join(lines) + "\n"


def plot_curves(results: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 5), sharey=True)
    for ax, kind in zip(axes, ("weighted", "unweighted")):
        for r in results["methods"]:
            c = r[kind]["curve"]
            ax.plot([0.0] + c["recall"], [1.0] + c["precision"], label=f"{r['method']} (AP {_fmt(r[kind]['ap'])})")
        ax.set_xlabel("recall")
        ax.set_title(f"pixel PR curves ({kind})")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("precision")
    axes[1].legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_report(config, methods: list[Method], items, frequencies: dict, cache, wall_seconds: float = 0.0,
                 n_computed: int = 0) -> dict:
    """Evaluate every method over ``items`` and write results.json, table.md, pr_curves.png."""
    source = config.source()
    counts = np.asarray(frequencies["counts"], np.float64)
    table = class_weights(counts, source.ood_ids, source.void_ids)
    names = [item.name for item in items]
    rules = None
    if config.min_pred_size is not None or config.min_gt_size is not None:
        default = SizeRules()
        rules = SizeRules(config.min_pred_size if config.min_pred_size is not None else default.min_pred_size,
                          config.min_gt_size if config.min_gt_size is not None else default.min_gt_size)
    rows = [evaluate_method(m, names, cache, source, table, config.bins, rules) for m in methods]
    class_names = source.class_names
    results = {
        "dataset": config.dataset, "root": str(config.root), "subset": config.subset, "split": config.split,
        "model": config.model, "n_images": len(names), "images": names,
        "edit": {k: getattr(config.edit, k) for k in ("guidance", "strength", "sampler", "steps", "t_start", "eta")},
        "class_weights": {class_names.get(i, str(i)): float(table[i]) for i in range(len(table))
                          if i in class_names and counts[i] > 0 or i in source.ood_ids},
        "class_frequency_frames": frequencies.get("frames"),
        "wall_seconds": wall_seconds, "images_computed": n_computed, "workers": config.workers,
        "created": time.strftime("%Y-%m-%d %H:%M:%S"), "host": platform.node(),
        "methods": rows,
    }
    out = Path(config.out)
    (out / "results.json").write_text(json.dumps(results, indent=1))
    (out / "table.md").write_text(markdown_table(results))
    if config.plots:
        plot_curves(results, out / "pr_curves.png")
    return results


__all__ = ["evaluate_method", "markdown_table", "plot_curves", "write_report"]
