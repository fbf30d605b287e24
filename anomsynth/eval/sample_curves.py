"""The instruments in ``eval``: ``--samples N`` (the N-seed mean map against the target's own
number of samples, 6 by default) and
``--anytime K`` (AUC-PR against the number of reverse steps done), read from the report's rows.

Both are ordinary methods of the run (``ours[samples=N]``, ``ours[anytime=k/K]``, see
:mod:`anomsynth.eval.methods`), so their figures carry the same bootstrap intervals and their
differences to ``ours`` are paired over the same resampled images.
"""

from __future__ import annotations

from pathlib import Path

from anomsynth.eval import bootstrap as B
from anomsynth.eval.methods import Method


def _row_figure(row: dict, kind: str = "weighted", key: str = "ap"):
    block = row[kind]
    return block.get(key), (block.get("ci95") or {}).get(key)


def summarize(methods: list[Method], rows: list[dict], cache, names: list[str], target: str = "ours",
              target_samples: int | None = None) -> dict:
    """``{"samples": {...}, "anytime": {...}}`` (keys only for instruments present in the run);
    ``target_samples``: the samples of the target's edit (the run's setting)."""
    rows_by_name = {r["method"]: r for r in rows}
    if target not in rows_by_name or not names:
        return {}
    base = rows_by_name[target]
    out: dict = {}
    for m in methods:
        if m.samples is not None and m.name == f"{target}[samples={m.samples}]" and m.name in rows_by_name:
            row = rows_by_name[m.name]
            (va, ca), (vb, cb) = _row_figure(row), _row_figure(base)
            sa, sb = row["_samples"].get("weighted.ap"), base["_samples"].get("weighted.ap")
            entry = {"method": m.name, "n": m.samples, "ap": va, "ci95": ca, "target_samples": target_samples,
                     "target_ap": vb, "target_ci95": cb,
                     "seeds_of_first_image": cache.load_meta(m, names[0]).get("seeds")}
            if sa is not None and sb is not None and len(sa):
                entry["difference"] = {**B.paired_difference(va, vb, sa, sb),
                                       "intervals_separate": B.intervals_separate(ca, cb)}
            out["samples"] = entry
    points = []
    for m in methods:
        if m.anytime is not None and m.name in rows_by_name:
            ap, ci = _row_figure(rows_by_name[m.name])
            meta = cache.load_meta(m, names[0])
            points.append(
                {
                    "method": m.name,
                    "k": m.anytime[0],
                    "of": m.anytime[1],
                    "steps_done": meta.get("steps_done"),
                    "total_steps": meta.get("total_steps"),
                    "t": meta.get("t"),
                    "ap": ap,
                    "ci95": ci,
                }
            )
    if points:
        points.sort(key=lambda p: p["k"])
        ap, ci = _row_figure(base)
        total = points[0]["total_steps"]
        points.append({"method": target, "k": points[0]["of"], "of": points[0]["of"], "steps_done": total,
                       "total_steps": total, "t": 0, "ap": ap, "ci95": ci})
        out["anytime"] = {"target": target, "points": points}
    return out


def markdown(summary: dict, with_ci) -> list[str]:
    """Lines for table.md; ``with_ci(value, [lo, hi])`` formats a figure with its interval."""
    lines: list[str] = []
    s = summary.get("samples")
    if s:
        n_target = s.get("target_samples")
        theirs = f"{n_target} seed{'s' if n_target != 1 else ''}" if n_target else "the target's setting"
        lines += ["", f"Seeds averaged (`--samples {s['n']}`): AUC-PR of the {s['n']}-seed mean map "
                  f"{with_ci(s['ap'], s['ci95'])} against {theirs} {with_ci(s['target_ap'], s['target_ci95'])}"]
        d = s.get("difference")
        if d:
            lines[-1] += (f"; paired difference ({s['n']} − {theirs}) {with_ci(d['difference'], d['ci95'])}, "
                          f"interval excludes 0: {'yes' if d['excludes_zero'] else 'no'}.")
    a = summary.get("anytime")
    if a:
        lines += ["", f"Anytime maps (`--anytime {a['points'][0]['of']}`): AUC-PR of `{a['target']}` computed from "
                  "mu0(x_t) after n of the reverse steps (the last row is the final map).", "",
                  "| steps done | t of x_t | AUC-PR |", "|---:|---:|---|"]
        lines += [f"| {p['steps_done']} / {p['total_steps']} | {p['t']} | {with_ci(p['ap'], p['ci95'])} |"
                  for p in a["points"]]
    return lines


def plot_anytime(summary: dict, path: Path) -> Path | None:
    """AUC-PR (with its 95% interval) against the steps done; None without anytime points."""
    a = summary.get("anytime")
    if not a:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = a["points"]
    x = [p["steps_done"] for p in points]
    y = [p["ap"] for p in points]
    lo = [p["ap"] - p["ci95"][0] if p["ci95"] else 0.0 for p in points]
    hi = [p["ci95"][1] - p["ap"] if p["ci95"] else 0.0 for p in points]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.errorbar(x, y, yerr=[lo, hi], marker="o", capsize=3)
    ax.set_xlabel(f"reverse steps done (of {points[-1]['total_steps']})")
    ax.set_ylabel("AUC-PR (weighted), 95% interval")
    ax.set_title(f"anytime maps of `{a['target']}`: how many steps are needed")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


__all__ = ["summarize", "markdown", "plot_anytime"]
