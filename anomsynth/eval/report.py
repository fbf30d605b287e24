"""Table I from the cached maps: figures with 95% bootstrap intervals, paired comparisons of
``ours`` against every other method, failure attribution; results.json, table.md, pr_curves.png
and ``failures/``. The figures of one method come from :mod:`anomsynth.eval.statistics`.

results.json, per method (``methods[i]``): ``weighted`` / ``unweighted`` hold the pixel figures
``ap``, ``auc_trapz``, ``auroc``, ``fpr95``, ``best_pixel_f1`` (and its threshold), the component
figures (SMIYC rules) ``f1_star``, ``f1_25``, ``f1_50``, ``f1_75``, ``siou_gt``, ``ppv``,
``f1_star_paper`` (paper rules), ``ci95: {figure: [lo, hi]}``, and ``calibrated`` (precision,
recall, F1, F1*, sIoU, PPV and the measured ID false-positive rate ``id_fpr`` at the model's
operating point, one block per rate, ``{"0.01": {...}, "0.05": {...}}``, with their ``ci95``; None
for maps on another scale); ``size_rules``; with ``--metric-variant
authors`` also ``authors`` (their AUC-PR, its normalised form, their segment F1, with ``ci95``).
Top level: ``operating_point`` (the calibrated thresholds per rate, or why there are none), ``comparisons`` (``ours``
minus each other method, paired bootstrap), ``failure_attribution`` and ``instruments`` (``eval
--samples`` / ``--anytime``: :mod:`anomsynth.eval.sample_curves`; anytime.png).
"""

from __future__ import annotations

import json
import math
import platform
import time
from pathlib import Path

import numpy as np

from anomsynth.eval import attribution as FA
from anomsynth.eval import bootstrap as B
from anomsynth.eval import sample_curves as INS
from anomsynth.eval.authors import image_frequency_labels
from anomsynth.eval.methods import Method
from anomsynth.eval.metrics import SizeRules, class_weights, frame_components
from anomsynth.eval.statistics import evaluate_method

COMPARED = ("weighted.ap", "weighted.f1_star", "weighted.f1_star_paper", "unweighted.ap")
COMPARED_AUTHORS = ("authors.auc_pr", "authors.segment_f1")


def _fmt(value, digits: int = 3) -> str:
    return "–" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def _with_ci(value, ci, digits: int = 3) -> str:
    if ci is None or not all(math.isfinite(v) for v in ci):
        return _fmt(value, digits)
    return f"{_fmt(value, digits)} [{ci[0]:.{digits - 1}f}, {ci[1]:.{digits - 1}f}]"


def _figure(row: dict, path: str):
    """(value, ci) of ``"weighted.ap"`` / ``"authors.segment_f1"`` in a results row."""
    part, key = path.split(".")
    block = row.get(part) or {}
    ci = (block.get("ci95") or {}).get(key)
    return block.get(key), ci


def compare(rows: list[dict], target: str = "ours", authors: bool = False) -> list[dict]:
    """``target`` minus each other method for the figures of COMPARED, paired over the same
    resampled images; plus whether the two methods' own intervals separate."""
    by_name = {r["method"]: r for r in rows}
    if target not in by_name:
        return []
    a = by_name[target]
    out = []
    for b in rows:
        if b is a:
            continue
        entry = {"method": b["method"], "label": b["label"]}
        for path in COMPARED + (COMPARED_AUTHORS if authors else ()):
            (va, ca), (vb, cb) = _figure(a, path), _figure(b, path)
            sa, sb = a["_samples"].get(path), b["_samples"].get(path)
            if va is None or vb is None or sa is None or sb is None or len(sa) == 0:
                continue
            entry[path] = {**B.paired_difference(va, vb, sa, sb), "intervals_separate": B.intervals_separate(ca, cb)}
        out.append(entry)
    return out


def _header(results: dict) -> list[str]:
    rules = results["methods"][0]["size_rules"]
    boot = results.get("bootstrap") or {}
    intervals = (f"[95% bootstrap interval over images, {boot['resamples']} resamples, seed {boot['seed']}]"
                 if boot.get("resamples") else "(no intervals: --bootstrap 0)")
    return [
        f"Dataset: {results['dataset']} ({results['subset']}), {results['n_images']} images, "
        f"model `{results['model']}`. "
        f"Each figure {intervals}. AUC-PR = average precision (scikit-learn), class-frequency weighted. "
        f"F1* = SegmentMeIfYouCan component F1 at the best-pixel-F1 threshold; SMIYC rules (500 / 100 px at "
        f"2048x1024 scaled by area, floor 4 px): pred >= {rules['smiyc']['min_pred_size']} px, GT >= "
        f"{rules['smiyc']['min_gt_size']} px; paper rules (authors' 500 px at 550x688 scaled, floor 4 px): "
        f"pred >= {rules['paper']['min_pred_size']} px, GT >= {rules['paper']['min_gt_size']} px. "
        "AUROC and FPR95 (false-positive rate at 95% true-positive rate) are SegmentMeIfYouCan's pixel figures.",
    ]


def _main_table(rows: list[dict]) -> list[str]:
    """The compact table: the headline figures (weighted, SMIYC rules) with intervals."""
    lines = ["", "| # | Method | AUC-PR | F1* (SMIYC rules) | F1* (paper rules) | AUROC | FPR95 | s/img "
                 "| paper RUGD AUC-PR / F1* |", "|---|---|---|---|---|---|---|---|---|"]
    for k, r in enumerate(rows, 1):
        w = r["weighted"]
        c = w.get("ci95") or {}
        paper = f"{r['paper']['rugd_auc_pr']:.3f} / {r['paper']['rugd_f1_star']:.3f}" if r["paper"] else "–"
        cells = [_with_ci(w.get(key), c.get(key)) for key in ("ap", "f1_star", "f1_star_paper", "auroc", "fpr95")]
        lines.append(f"| {k} | {r['label']} (`{r['method']}`) | " + " | ".join(cells) +
                     f" | {r['seconds_per_image']['total']:.2f} | {paper} |")
    return lines


FULL_COLUMNS = (("ap", "AUC-PR"), ("auc_trapz", "AUC-PR (trapz)"), ("auroc", "AUROC"), ("fpr95", "FPR95"),
                ("best_pixel_f1", "best pixel F1"), ("siou_gt", "sIoU (GT)"), ("ppv", "PPV"), ("f1_25", "F1 @0.25"),
                ("f1_50", "F1 @0.5"), ("f1_75", "F1 @0.75"), ("f1_star", "F1*"), ("f1_star_paper", "F1* (paper rules)"))


def _full_table(rows: list[dict]) -> list[str]:
    """Every figure, weighted and unweighted, with its interval."""
    lines = ["", "Every figure, class-frequency weighted and unweighted (SegmentMeIfYouCan's own numbers are the "
                 "unweighted ones): pixel AUC-PR, AUROC, FPR95, best pixel F1; per component (SMIYC rules) the mean "
                 "sIoU of the GT components, the mean PPV (precision) of the predicted components, F1 at sIoU "
                 "0.25 / 0.5 / 0.75 and F1* (their mean over 0.25 ... 0.75).", "",
             "| Method | kind | " + " | ".join(name for _, name in FULL_COLUMNS) + " |",
             "|---|---|" + "---|" * len(FULL_COLUMNS)]
    for r in rows:
        for kind in ("weighted", "unweighted"):
            block = r[kind]
            c = block.get("ci95") or {}
            cells = [_with_ci(block.get(key), c.get(key)) for key, _ in FULL_COLUMNS]
            lines.append(f"| `{r['method']}` | {kind} | " + " | ".join(cells) + " |")
    return lines


def _calibrated_table(results: dict) -> list[str]:
    """The figures at the model's operating point (one row per method and rate) beside those at
    the best (test-label) threshold."""
    point = results.get("operating_point") or {}
    if not point.get("thresholds"):
        return ["", f"Calibrated thresholds: n/a ({point.get('missing', 'no operating point')})."]
    rates = ", ".join(f"{100 * float(r):g}% -> {t:.4g}" for r, t in point["thresholds"].items())
    lines = ["", f"At the calibrated thresholds (the map score above which a given share of the pixels of the "
                 f"model's {point['id_images']} ID calibration images lie: {rates}; chosen without test labels), "
                 "pixels above the threshold predicted anomalous; beside them the best-threshold figures "
                 "(threshold chosen on the test labels). Precision, recall, pixel F1 and F1* (SMIYC rules) "
                 "class-frequency weighted; 'ID FPR' = the measured share of this split's ID pixels above the "
                 "threshold (unweighted, the calibration's own measure; the target beside it). n/a: baselines and "
                 "other analyses make maps on another scale than the detector's, so no calibrated threshold "
                 "applies to them.", "",
             "| Method | target ID FPR | threshold | precision | recall | pixel F1 | F1* | ID FPR (measured) "
             "| best pixel F1 | F1* (best threshold) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in results["methods"]:
        w = r["weighted"]
        best = f"{_fmt(w['best_pixel_f1'])} | {_fmt(w['f1_star'])}"
        if not w.get("calibrated"):
            lines.append(f"| `{r['method']}` | n/a | n/a | n/a | n/a | n/a | n/a | n/a | {best} |")
            continue
        for rate, cal in w["calibrated"].items():
            uncal = r["unweighted"]["calibrated"][rate]
            c, uc = cal.get("ci95") or {}, uncal.get("ci95") or {}
            cells = [_with_ci(cal[key], c.get(key)) for key in ("precision", "recall", "f1", "f1_star")]
            lines.append(f"| `{r['method']}` | {100 * float(rate):g}% | {cal['threshold']:.4g} | " + " | ".join(cells) +
                         f" | {_with_ci(uncal['id_fpr'], uc.get('id_fpr'), 4)} | {best} |")
    return lines


def _authors_table(rows: list[dict]) -> list[str]:
    lines = [
        "",
        "Authors' definitions (`--metric-variant authors`, see anomsynth/eval/authors.py): soft labels "
        "1 - image frequency; AUC-PR = trapezoid under the interpolated weighted PR curve; normalised = "
        "divided by a perfect map's; segment F1 = best over thresholds 0.2...0.9 of label segments "
        f">= {rows[0]['authors']['segment_size']} px.",
        "",
        "| # | Method | AUC-PR (authors) | AUC-PR (authors, normalised) | segment F1 (authors) | best threshold |",
        "|---|---|---|---|---|---|",
    ]
    for k, r in enumerate(rows, 1):
        a, c = r["authors"], r["authors"].get("ci95") or {}
        lines.append(f"| {k} | `{r['method']}` | {_with_ci(a['auc_pr'], c.get('auc_pr'))} | "
                     f"{_with_ci(a['auc_pr_norm'], c.get('auc_pr_norm'))} | "
                     f"{_with_ci(a['segment_f1'], c.get('segment_f1'))} | {a['segment_threshold']:.1f} |")
    return lines


def _comparisons_table(comparisons: list[dict]) -> list[str]:
    lines = [
        "",
        "`ours` minus each method, paired bootstrap (same resampled images); 'yes' = the difference's "
        "95% interval excludes 0 / the two methods' own intervals separate.",
        "",
        "| Method | Δ AUC-PR | excl. 0 / separate | Δ F1* (SMIYC rules) | excl. 0 / separate |",
        "|---|---|---|---|---|",
    ]
    for c in comparisons:
        cells = []
        for path in ("weighted.ap", "weighted.f1_star"):
            d = c.get(path)
            if d is None:
                cells += ["–", "–"]
                continue
            cells += [_with_ci(d["difference"], d["ci95"]),
                      f"{'yes' if d['excludes_zero'] else 'no'} / {'yes' if d['intervals_separate'] else 'no'}"]
        lines.append(f"| `{c['method']}` | " + " | ".join(cells) + " |")
    return lines


def _attribution_table(fa: dict) -> list[str]:
    if "counts" not in fa:
        return ["", f"Failure attribution: skipped ({fa.get('skipped')})."]
    lines = [
        "",
        f"Failure attribution of `{fa['method']}`: {fa['n_missed']} of {fa['n_gt_components']} GT components "
        f"missed (sIoU < {fa['siou_missed']} at threshold {fa['threshold']:.4g}); crops in `failures/`.",
        "",
        "| cause | components | meaning |",
        "|---|---|---|",
    ]
    return lines + [f"| {c} | {fa['counts'][c]} | {FA.CAUSE_TEXT[c]} |" for c in FA.CAUSES]


def markdown_table(results: dict) -> str:
    """table.md: the compact main table, every figure, the calibrated threshold's figures, then the
    authors' figures, the paired comparisons, the instruments and the failure attribution."""
    rows = results["methods"]
    if not rows:
        return "(no methods)\n"
    lines = _header(results) + _main_table(rows) + _full_table(rows) + _calibrated_table(results)
    if results.get("metric_variant") == "authors":
        lines += _authors_table(rows)
    if results.get("comparisons"):
        lines += _comparisons_table(results["comparisons"])
    lines += INS.markdown(results.get("instruments") or {}, _with_ci)
    if results.get("failure_attribution"):
        lines += _attribution_table(results["failure_attribution"])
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


class _Attribution:
    """Collects the missed components of one method image by image (needs its raw maps and edits)."""

    def __init__(self, method: Method, items, cache, source):
        self.method, self.cache, self.source = method, cache, source
        self.items = {item.name: item for item in items}
        self.cases, self.n_gt, self.skipped, self.threshold = [], 0, None, None

    def __call__(self, name, anomaly, label, threshold, rules, weight):
        self.threshold, self.rules = threshold, rules
        raw = self.cache.load_raw(self.method, name)
        key = self.cache.load_meta(self.method, name).get("edit_key")
        edited = self.cache.load_edit(key, name) if key else None
        if raw is None or edited is None:
            self.skipped = "raw map or edit not cached (cache from an older version): rerun into a new folder"
            return
        image, _ = self.source.load(self.items[name])
        ood, void = self.source.masks(label)
        self.n_gt += len(frame_components(anomaly >= threshold, ood, void, weight, rules).siou)
        change = FA.rgb_change(image, edited)
        for case in FA.attribute_frame(change, raw, anomaly, ood, void, threshold, rules, weight):
            self.cases.append({"image": name, **case})

    def finish(self, out: Path, lowest_score: float, plots: bool) -> dict:
        if self.skipped:
            return {"method": self.method.name, "skipped": self.skipped}
        if self.threshold is None:
            return {"method": self.method.name, "skipped": "no threshold (no OOD pixels)"}
        summary = FA.summarize(self.cases, self.threshold)
        score_range = FA.crop_score_range(lowest_score, self.threshold)
        folder = out / "failures"
        for old in folder.glob("*.png") if folder.is_dir() else ():
            old.unlink()
        for cause, cases in summary["worst"].items():
            for k, case in enumerate(cases):
                if not plots:
                    continue
                name = case["image"]
                image, label = self.source.load(self.items[name])
                ood, _ = self.source.masks(label)
                frame = frame_components(np.zeros_like(ood), ood, np.zeros_like(ood), None, self.rules)
                key = self.cache.load_meta(self.method, name)["edit_key"]
                anomaly, _ = self.cache.load_map(self.method, name)
                file = folder / f"{cause}_{k + 1}_{name}.png"
                FA.write_crop(
                    file,
                    image,
                    self.cache.load_edit(key, name),
                    self.cache.load_raw(self.method, name),
                    anomaly,
                    ood,
                    frame.gt_labels == case["component"],
                    case["bbox"],
                    score_range,
                    f"{name}: {cause} (sIoU {case['siou']:.2f}, change ratio {case['change_ratio']:.1f}, "
                    f"raw {case['raw_mean']:.3g}, final {case['final_mean']:.3g}, threshold {self.threshold:.3g} "
                    f"= mid colour scale)",
                )
                case["crop"] = str(file.relative_to(out))
        return {"method": self.method.name, "threshold": self.threshold, "siou_missed": FA.SIOU_MISSED,
                "edit_ratio": FA.EDIT_RATIO, "size_rules": {"min_pred_size": self.rules.min_pred_size,
                                                            "min_gt_size": self.rules.min_gt_size},
                "n_gt_components": self.n_gt, **summary, "causes": FA.CAUSE_TEXT}


def _attribution_target(methods: list[Method]) -> Method | None:
    detectors = [m for m in methods if not (m.is_baseline or m.is_oracle)]
    return next((m for m in detectors if m.name == "ours"), detectors[0] if detectors else None)


def operating_point(model: str, fprs=(0.01, 0.05), analysis=None) -> dict:
    """The model's calibrated thresholds at ID pixel false-positive rates ``fprs``, as
    ``Detector.operating_point`` reads them for the run's analysis (``analysis``; None: eval's
    default): ``{"fprs", "thresholds": {"0.01": t, ...}, "id_images", "pixels"}``, or
    ``{"fprs", "thresholds": None, "missing": why}``."""
    from anomsynth.analysis.fusion import calibration_path
    from anomsynth.eval.config import eval_analysis_base
    from anomsynth.pipeline import Detector, DetectorConfig

    fprs = [float(f) for f in fprs]
    config = DetectorConfig(model=str(model), analysis=analysis or eval_analysis_base(), device="cpu")
    point = Detector(config).operating_point
    if point is None:
        if config.analysis.features != "fused":
            why = "the run's analysis is not the fused one the calibration describes"
        elif calibration_path(model) is None:
            why = "the model has no calibration"
        else:
            why = "the model's calibration has no operating point"
        return {"fprs": fprs, "thresholds": None, "missing": why}
    return {"fprs": fprs, "thresholds": {f"{f:g}": point.threshold_at(f) for f in fprs},
            "id_images": point.id_images, "pixels": point.pixels}


def on_detector_scale(method: Method) -> bool:
    """Is the method's map on the detector's calibrated scale (the run's analysis, unchanged)? Only
    then does the operating point's threshold apply to it."""
    return not method.is_baseline and not method.analysis


def _rules(config) -> SizeRules | None:
    if config.min_pred_size is None and config.min_gt_size is None:
        return None
    default = SizeRules()
    return SizeRules(config.min_pred_size if config.min_pred_size is not None else default.min_pred_size,
                     config.min_gt_size if config.min_gt_size is not None else default.min_gt_size, "smiyc")


def write_report(config, methods: list[Method], items, frequencies: dict, cache, wall_seconds: float = 0.0,
                 n_computed: int = 0) -> dict:
    """Evaluate every method over ``items`` and write results.json, table.md, pr_curves.png, failures/."""
    source = config.source()
    counts = np.asarray(frequencies["counts"], np.float64)
    table = class_weights(counts, source.ood_ids, source.void_ids)
    authors = config.metric_variant == "authors"
    soft = (
        image_frequency_labels(frequencies["image_counts"], frequencies["frames"], source.ood_ids) if authors else None
    )
    names = [item.name for item in items]
    draws = B.resample_counts(len(names), config.bootstrap, config.bootstrap_seed) if config.bootstrap else \
        np.zeros((0, len(names)), np.int64)
    target = _attribution_target(methods) if getattr(config, "attribution", True) else None
    collector = _Attribution(target, items, cache, source) if target else None
    point = operating_point(config.model, config.calibrated_fprs, config.analysis)
    calibrated = point["thresholds"]
    rows = [evaluate_method(m, names, cache, source, table, config.bins, _rules(config), draws, soft,
                            collector if m is target else None, calibrated if on_detector_scale(m) else None)
            for m in methods]
    out = Path(config.out)
    comparisons = compare(rows, target.name if target else "ours", authors)
    class_names = source.class_names
    results = {
        "dataset": config.dataset, "root": str(config.root), "subset": config.subset, "split": config.split,
        "model": config.model, "n_images": len(names), "images": names, "metric_variant": config.metric_variant,
        "bootstrap": {"resamples": int(len(draws)), "seed": config.bootstrap_seed, "level": B.LEVEL,
                      "coarse_bins": B.COARSE_BINS, "method": "percentile, images resampled with replacement"},
        "edit": {k: getattr(config.edit, k) for k in ("guidance", "strength", "sampler", "steps", "t_start", "eta",
                                                      "samples", "robust_scale")},
        "class_weights": {class_names.get(i, str(i)): float(table[i]) for i in range(len(table))
                          if i in class_names and counts[i] > 0 or i in source.ood_ids},
        "class_frequency_frames": frequencies.get("frames"),
        "wall_seconds": wall_seconds, "images_computed": n_computed, "workers": config.workers,
        "created": time.strftime("%Y-%m-%d %H:%M:%S"), "host": platform.node(),
        "operating_point": point,
        "methods": [{k: v for k, v in r.items() if k != "_samples"} for r in rows],
        "comparisons": comparisons,
    }
    ours = next((m for m in methods if m.name == "ours"), None)
    results["instruments"] = INS.summarize(methods, rows, cache, names, "ours",
                                           ours.edit_config(config.edit).samples if ours else None)
    if collector is not None:
        target_row = next(r for r in rows if r["method"] == target.name)
        results["failure_attribution"] = collector.finish(out, target_row["score_range"][0], config.plots)
    (out / "results.json").write_text(json.dumps(results, indent=1))
    (out / "table.md").write_text(markdown_table(results))
    if config.plots:
        plot_curves(results, out / "pr_curves.png")
        INS.plot_anytime(results["instruments"], out / "anytime.png")
    return results


__all__ = ["compare", "markdown_table", "plot_curves", "write_report", "operating_point", "on_detector_scale"]
