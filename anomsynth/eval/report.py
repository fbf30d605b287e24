"""Table I from the cached maps: figures with 95% bootstrap intervals, paired comparisons of
``ours`` against every other method, failure attribution; results.json, table.md, pr_curves.png
and ``failures/``. The figures of one method come from :mod:`anomsynth.eval.statistics`.

results.json, per method (``methods[i]``): ``weighted`` / ``unweighted`` hold ``ap``,
``auc_trapz``, ``best_pixel_f1``, ``f1_star`` (SMIYC rules), ``f1_star_paper`` (paper rules) ...
and ``ci95: {figure: [lo, hi]}``; ``size_rules``; with ``--metric-variant authors`` also
``authors`` (their AUC-PR, its normalised form, their segment F1, with ``ci95``). Top level:
``comparisons`` (``ours`` minus each other method, paired bootstrap), ``failure_attribution`` and
``instruments`` (``eval --samples`` / ``--anytime``: :mod:`anomsynth.eval.sample_curves`; anytime.png).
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


def _with_ci(value, ci) -> str:
    if ci is None or not all(math.isfinite(v) for v in ci):
        return _fmt(value)
    return f"{_fmt(value)} [{ci[0]:.2f}, {ci[1]:.2f}]"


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


def markdown_table(results: dict) -> str:
    rows = results["methods"]
    if not rows:
        return "(no methods)\n"
    rules = rows[0]["size_rules"]
    boot = results.get("bootstrap") or {}
    intervals = (f"[95% bootstrap interval over images, {boot['resamples']} resamples, seed {boot['seed']}]"
                 if boot.get("resamples") else "(no intervals: --bootstrap 0)")
    lines = [
        f"Dataset: {results['dataset']} ({results['subset']}), {results['n_images']} images, "
        f"model `{results['model']}`. "
        f"Each figure {intervals}. AUC-PR = average precision (scikit-learn), class-frequency weighted. "
        f"F1* = SegmentMeIfYouCan component F1 at the best-pixel-F1 threshold; SMIYC rules (500 / 100 px at "
        f"2048x1024 scaled by area, floor 4 px): pred >= {rules['smiyc']['min_pred_size']} px, GT >= "
        f"{rules['smiyc']['min_gt_size']} px; paper rules (authors' 500 px at 550x688 scaled, floor 4 px): "
        f"pred >= {rules['paper']['min_pred_size']} px, GT >= {rules['paper']['min_gt_size']} px.",
        "",
        "| # | Method | AUC-PR | F1* (SMIYC rules) | F1* (paper rules) | AUC-PR (trapz) | best pixel F1 "
        "| AUC-PR unweighted | F1* unweighted | s/img | paper RUGD AUC-PR / F1* |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for k, r in enumerate(rows, 1):
        w, u = r["weighted"], r["unweighted"]
        wc, uc = w.get("ci95") or {}, u.get("ci95") or {}
        paper = f"{r['paper']['rugd_auc_pr']:.3f} / {r['paper']['rugd_f1_star']:.3f}" if r["paper"] else "–"
        lines.append(
            f"| {k} | {r['label']} (`{r['method']}`) | {_with_ci(w['ap'], wc.get('ap'))} | "
            f"{_with_ci(w['f1_star'], wc.get('f1_star'))} | {_with_ci(w['f1_star_paper'], wc.get('f1_star_paper'))} | "
            f"{_with_ci(w['auc_trapz'], wc.get('auc_trapz'))} | {_fmt(w['best_pixel_f1'])} | "
            f"{_with_ci(u['ap'], uc.get('ap'))} | {_with_ci(u['f1_star'], uc.get('f1_star'))} | "
            f"{r['seconds_per_image']['total']:.2f} | {paper} |"
        )
    if results.get("metric_variant") == "authors":
        lines += [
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
    if results.get("comparisons"):
        lines += [
            "",
            "`ours` minus each method, paired bootstrap (same resampled images); 'yes' = the difference's "
            "95% interval excludes 0 / the two methods' own intervals separate.",
            "",
            "| Method | Δ AUC-PR | excl. 0 / separate | Δ F1* (SMIYC rules) | excl. 0 / separate |",
            "|---|---|---|---|---|",
        ]
        for c in results["comparisons"]:
            cells = []
            for path in ("weighted.ap", "weighted.f1_star"):
                d = c.get(path)
                if d is None:
                    cells += ["–", "–"]
                    continue
                cells += [_with_ci(d["difference"], d["ci95"]),
                          f"{'yes' if d['excludes_zero'] else 'no'} / {'yes' if d['intervals_separate'] else 'no'}"]
            lines.append(f"| `{c['method']}` | " + " | ".join(cells) + " |")
    lines += INS.markdown(results.get("instruments") or {}, _with_ci)
    fa = results.get("failure_attribution")
    if fa and "counts" in fa:
        lines += [
            "",
            f"Failure attribution of `{fa['method']}`: {fa['n_missed']} of {fa['n_gt_components']} GT components "
            f"missed (sIoU < {fa['siou_missed']} at threshold {fa['threshold']:.4g}); crops in `failures/`.",
            "",
            "| cause | components | meaning |",
            "|---|---|---|",
        ]
        lines += [f"| {c} | {fa['counts'][c]} | {FA.CAUSE_TEXT[c]} |" for c in FA.CAUSES]
    elif fa:
        lines += ["", f"Failure attribution: skipped ({fa.get('skipped')})."]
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
    rows = [evaluate_method(m, names, cache, source, table, config.bins, _rules(config), draws, soft,
                            collector if m is target else None) for m in methods]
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


__all__ = ["compare", "markdown_table", "plot_curves", "write_report"]
