"""The speed/quality frontier of the built-in model: AUC-PR against seconds per map over samples x steps.

Quality comes from ``eval`` runs (validation splits), one method per point, so the points are paired
over the same images and ``ours`` (the default) is the reference of every paired difference:

    M="ours,ours[samples=1,steps=8],ours[samples=3,steps=8],ours[samples=12,steps=8],..."
    OMP_NUM_THREADS=1 python -m anomsynth eval --dataset world --root data/world --n 30 -o runs/frontier-world \
        --methods "$M" --no-attribution --threads 1

Speed: one thread, a 256x320 input (the app's example size), ``Detector.detect`` with the default
analysis and each point's edit; process CPU seconds (the work done, robust to other jobs on a
shared machine), the fastest of ``--repeats`` rounds after a warm-up:

    OMP_NUM_THREADS=1 python experiments/frontier.py --time --methods "$M" --timings runs/frontier-times.json

Then the figure and a markdown table:

    python experiments/frontier.py --plot runs/frontier-world,runs/frontier-novel --timings runs/frontier-times.json \
        --figure docs/images/frontier.png
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

ROOT = Path(__file__).resolve().parents[1]
BUDGET_S = 10.0  # the app's target per map


def time_methods(methods: str, image_path: str, repeats: int) -> dict:
    """{method: {"cpu_s", "wall_s", "samples", "steps"}} for one map at the image's size, one thread."""
    import torch

    from anomsynth.diffusion.edit_config import EditConfig
    from anomsynth.eval.method_names import resolve_all
    from anomsynth.imageio import load_image
    from anomsynth.pipeline import Detector, DetectorConfig

    torch.set_num_threads(1)
    image = load_image(image_path)
    detectors, shared = {}, None
    for method in resolve_all(methods):  # the edit of each eval method, the default analysis
        detectors[method.name] = Detector(DetectorConfig(edit=method.edit_config(EditConfig())), denoiser=shared)
        shared = detectors[method.name].denoiser
    next(iter(detectors.values())).detect(image)  # warm-up: model load, first calls
    best: dict = {}
    for _ in range(repeats):
        for m, detector in detectors.items():
            cpu, wall = time.process_time(), time.perf_counter()
            detector.detect(image)
            cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
            if cpu < best.get(m, {}).get("cpu_s", float("inf")):
                edit = detector.config.edit
                best[m] = {"cpu_s": cpu, "wall_s": wall, "samples": edit.samples, "steps": edit.resolved_steps}
    return {"image": Path(image_path).name, "size": list(image.shape[-2:]), "threads": 1, "repeats": repeats,
            "load_1min": os.getloadavg()[0], "methods": best}


def frontier_rows(results: dict, timings: dict) -> list[dict]:
    """One row per method of an eval run: AP / F1* with intervals, the paired AP difference to ``ours``,
    the timing; sorted by time."""
    diffs = {c["method"]: c for c in results.get("comparisons", [])}
    rows = []
    for r in results["methods"]:
        t = timings["methods"].get(r["method"])
        if t is None:
            continue
        w = r["weighted"]
        d = diffs.get(r["method"], {}).get("weighted.ap")
        # the comparison is ours minus this method; the table reports this method minus ours
        rows.append({"method": r["method"], "samples": t["samples"], "steps": t["steps"], "cpu_s": t["cpu_s"],
                     "ap": w["ap"], "ap_ci": w["ci95"]["ap"], "f1_star": w["f1_star"], "f1_ci": w["ci95"]["f1_star"],
                     "ap_vs_default": None if d is None else -d["difference"],
                     "ap_vs_default_ci": None if d is None else [-d["ci95"][1], -d["ci95"][0]]})
    return sorted(rows, key=lambda row: row["cpu_s"])


def pareto(rows: list[dict]) -> list[dict]:
    """The rows no faster row beats in AP (rows sorted by time)."""
    best, out = -1.0, []
    for row in rows:
        if row["ap"] > best:
            out.append(row)
            best = row["ap"]
    return out


def markdown(split: str, rows: list[dict]) -> str:
    lines = [f"**{split}**", "",
             "| samples × steps | CPU s / map | AUC-PR [95%] | F1\\* [95%] | AUC-PR − default [95%] |",
             "|---|---:|---|---|---|"]
    for r in rows:
        diff = "–" if r["ap_vs_default"] is None else (
            f"{r['ap_vs_default']:+.3f} [{r['ap_vs_default_ci'][0]:+.3f}, {r['ap_vs_default_ci'][1]:+.3f}]")
        name = f"{r['samples']} × {r['steps']}" + (" (default)" if r["method"] == "ours" else "")
        lines.append(f"| {name} | {r['cpu_s']:.2f} | {r['ap']:.3f} [{r['ap_ci'][0]:.2f}, {r['ap_ci'][1]:.2f}] | "
                     f"{r['f1_star']:.3f} [{r['f1_ci'][0]:.2f}, {r['f1_ci'][1]:.2f}] | {diff} |")
    return "\n".join(lines) + "\n"


def plot(runs: list[str], timings: dict, figure: str) -> None:
    """Left: AUC-PR against CPU seconds per map, the frontier and the default (star); right: each point's
    paired AUC-PR difference to the default with its 95% interval (what the choice of a preset rests on)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FixedLocator, NullLocator

    fig, (ax, dax) = plt.subplots(1, 2, figsize=(11, 4.2))
    for k, (run, colour) in enumerate(zip(runs, ("tab:blue", "tab:orange", "tab:green"))):
        results = json.loads((Path(run) / "results.json").read_text())
        rows = frontier_rows(results, timings)
        split = Path(results["root"]).name
        print(markdown(f"{split} ({results['n_images']} images)", rows))
        ax.plot([r["cpu_s"] for r in rows], [r["ap"] for r in rows], "o", color=colour, alpha=0.5,
                label=f"{split}: all points")
        front = pareto(rows)
        ax.plot([r["cpu_s"] for r in front], [r["ap"] for r in front], "-", color=colour, label=f"{split}: frontier")
        for r in rows:
            ax.annotate(f"{r['samples']}×{r['steps']}", (r["cpu_s"], r["ap"]), textcoords="offset points",
                        xytext=(4, 4 if r["samples"] >= r["steps"] else -10), fontsize=7, color=colour)
        default = next(r for r in rows if r["method"] == "ours")
        ax.plot([default["cpu_s"]], [default["ap"]], "*", color=colour, markersize=14, markeredgecolor="black")
        paired = [r for r in rows if r["ap_vs_default"] is not None]
        shift = 1.0 + 0.02 * (k - 0.5)  # the splits side by side at each time
        dax.errorbar([r["cpu_s"] * shift for r in paired], [r["ap_vs_default"] for r in paired],
                     yerr=[[r["ap_vs_default"] - r["ap_vs_default_ci"][0] for r in paired],
                           [r["ap_vs_default_ci"][1] - r["ap_vs_default"] for r in paired]],
                     fmt="o", color=colour, capsize=2, label=split)
        for r in paired:
            dax.annotate(f"{r['samples']}×{r['steps']}", (r["cpu_s"] * shift, r["ap_vs_default"]),
                         textcoords="offset points", xytext=(4, 2), fontsize=7, color=colour)
    dax.axhline(0.0, color="black", linewidth=1)
    ticks = [2, 3, 5, 10, 20, 30]
    for a in (ax, dax):
        a.axvline(BUDGET_S, color="grey", linestyle="--", linewidth=1)
        a.set_xscale("log")
        a.xaxis.set_major_locator(FixedLocator(ticks))
        a.xaxis.set_minor_locator(NullLocator())
        a.set_xticklabels([str(t) for t in ticks])
        a.set_xlabel(f"CPU seconds per map (one thread, {timings['size'][0]}×{timings['size'][1]} input)")
    ax.text(BUDGET_S, ax.get_ylim()[0], " 10 s", color="grey", va="bottom", fontsize=8)
    ax.set_ylabel("AUC-PR (class-frequency weighted)")
    ax.set_title("Built-in model v3: samples × DDIM steps (star: the default)", fontsize=10)
    ax.legend(fontsize=7, loc="lower right")
    dax.set_ylabel("AUC-PR − default's, paired [95%]")
    dax.set_title("Each point against the default, on the same images", fontsize=10)
    dax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    Path(figure).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(figure, dpi=120)
    print(f"wrote {figure}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--time", action="store_true", help="time each method's map and write --timings")
    parser.add_argument("--methods", default="ours,ours[samples=1,steps=8],ours[samples=12,steps=8]")
    parser.add_argument("--image", default=str(ROOT / "assets/examples/world-011-park.png"))
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--timings", default="runs/frontier-times.json")
    parser.add_argument("--plot", default=None, help="comma-separated eval output folders")
    parser.add_argument("--figure", default="docs/images/frontier.png")
    args = parser.parse_args()
    if args.time:
        timings = time_methods(args.methods, args.image, args.repeats)
        Path(args.timings).parent.mkdir(parents=True, exist_ok=True)
        Path(args.timings).write_text(json.dumps(timings, indent=1))
        print(json.dumps(timings))
    if args.plot:
        plot(args.plot.split(","), json.loads(Path(args.timings).read_text()), args.figure)


if __name__ == "__main__":
    main()
