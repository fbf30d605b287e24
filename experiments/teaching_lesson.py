"""The figures and tables of docs/teaching.md: five guided experiments on the teaching toys.

Run:  OMP_NUM_THREADS=1 python experiments/teaching_lesson.py [--out docs/images] [--samples 1000]

1. y between two modes: every mode's samples and component masses (teaching-between.png);
2. raising lambda: each mode's distance to the target and where forward matching diverges
   (teaching-lambda.png);
3. reverse against reverse-approx, with y off the data: the paths at mid-run and the result
   (teaching-jacobian.png);
4. steps: the sampler's own error, exact in 1-D (ideal's variance ratio) and sampled in 2-D
   (ideal's distance against the exact sample's floor) (teaching-steps.png);
plus the samples with y off the data (teaching-offdata.png) and the 1-D tab's figure at its
defaults (teaching-1d.png). Prints the tables the page quotes.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from anomsynth.diffusion.toy2d import MODES, PRESETS, Toy2DExperiment, run_toy2d  # noqa: E402
from anomsynth.ui.teaching import COLOURS, steps_axis, toy_comparison  # noqa: E402
from anomsynth.ui.teaching2d import mixture_comparison, trajectory_figure  # noqa: E402

LAMS = (0.5, 1, 2, 5, 10, 15, 20)
STEPS = (10, 20, 50, 100, 200)


def masses(stats: dict) -> str:
    if stats["diverged"]:
        return f"diverged at step {stats['diverged']['step']}"
    return " / ".join(f"{m:.2f}" for m in stats["component_mass"])


def outside(stats: dict) -> str:
    if stats["diverged"]:
        return ""
    return f"{100 * stats['outside_target']:.1f} %"


def distance(stats: dict) -> str:
    if stats["diverged"]:
        return f"diverged (step {stats['diverged']['step']})"
    return f"{stats['distance']:.3f} ± {stats['distance_ci95']:.3f}"


def between(out: Path, samples: int) -> None:
    components, y, lam, _ = PRESETS["two modes, y between"]
    fig, _, state = mixture_comparison(json.dumps(components), *y, lam, samples=samples)
    fig.savefig(out / "teaching-between.png")
    result = state["result"]
    print("\n## 1. y between two modes (lam = 2, DDIM 50)\n")
    print("| | mass on components 1 / 2 | outside the target's 99.9 % ellipses | sliced W1 to the target |\n"
          "|---|---|---:|---:|")
    print(f"| exact target | {' / '.join(f'{w:.2f}' for w in result.target.weights.tolist())} | "
          f"{100 * result.floor['outside_target']:.1f} % (an exact sample) | "
          f"{result.floor['distance']:.3f} ± {result.floor['distance_ci95']:.3f} (an exact sample) |")
    print(f"| prior | {' / '.join(f'{w:.2f}' for w in result.prior.weights.tolist())} | | |")
    for mode, stats in result.stats.items():
        print(f"| {mode} | {masses(stats)} | {outside(stats)} | {distance(stats)} |")


def raising_lambda(out: Path, samples: int) -> None:
    components, y, _, _ = PRESETS["two modes, y between"]
    rows, curves = [], {m: [] for m in MODES}
    for lam in LAMS:
        result = run_toy2d(Toy2DExperiment(components, y, lam, samples=samples))
        rows.append((lam, result))
        for mode, stats in result.stats.items():
            curves[mode].append(np.nan if stats["diverged"] else stats["distance"])
    print("\n## 2. raising lambda (two modes, y between; DDIM 50): sliced W1 to the target\n")
    print("| lam | target's mass on 1 / 2 | " + " | ".join(MODES) + " |\n|---:|---|" + "---:|" * len(MODES))
    for lam, result in rows:
        weights = " / ".join(f"{w:.2f}" for w in result.target.weights.tolist())
        print(f"| {lam:g} | {weights} | " + " | ".join(distance(result.stats[m]) for m in MODES) + " |")
    fig = Figure(figsize=(7.5, 4.2), dpi=100, layout="constrained")
    ax = fig.subplots()
    top = 1.1 * np.nanmax([v for values in curves.values() for v in values])
    for mode, values in curves.items():
        ax.plot(LAMS, values, marker="o", color=COLOURS[mode], label=mode)
        gone = [lam for lam, v in zip(LAMS, values) if np.isnan(v)]
        if gone:
            ax.plot(gone, [top] * len(gone), "x", ms=9, color=COLOURS[mode], label=f"{mode}: diverged")
    ax.set_xscale("log")
    ax.set_xlabel("λ")
    ax.set_ylabel("sliced W1 to the exact target")
    ax.set_title("two modes, y between: the distance to the target as λ grows (×: the run diverged)", fontsize=9)
    ax.legend(fontsize=7, frameon=False, ncol=2)
    fig.savefig(out / "teaching-lambda.png")


def jacobian(out: Path, samples: int) -> None:
    components, y, lam, _ = PRESETS["y off the data"]
    fig, _, state = mixture_comparison(json.dumps(components), *y, lam, samples=samples)
    result = state["result"]
    trajectory_figure(state, 25).savefig(out / "teaching-jacobian.png")
    print("\n## 3. reverse against reverse-approx (y off the data, lam = 2, DDIM 50)\n")
    print("| | mean (x, y) | mass on 1 / 2 | outside the target's 99.9 % ellipses | sliced W1 |\n"
          "|---|---|---|---:|---:|")
    t = result.target.mean().tolist()
    print(f"| exact target | ({t[0]:.3f}, {t[1]:.3f}) | "
          f"{' / '.join(f'{w:.2f}' for w in result.target.weights.tolist())} | "
          f"{100 * result.floor['outside_target']:.1f} % (an exact sample) | "
          f"{result.floor['distance']:.3f} (an exact sample) |")
    for mode, stats in result.stats.items():
        if stats["diverged"]:
            print(f"| {mode} | {distance(stats)} | | | |")
            continue
        m, c = stats["mean"], stats["mean_ci95"]
        print(f"| {mode} | ({m[0]:.3f} ± {c[0]:.3f}, {m[1]:.3f} ± {c[1]:.3f}) | {masses(stats)} | {outside(stats)} | "
              f"{distance(stats)} |")
    fig.savefig(out / "teaching-offdata.png")


def steps(out: Path, samples: int) -> None:
    components, y, lam, _ = PRESETS["two modes, y between"]
    fig = Figure(figsize=(11, 4.0), dpi=100, layout="constrained")
    left, right = fig.subplots(1, 2)
    steps_axis(left, 0.5, 0.3, -0.5, 2.0, "ddim", 50)
    left.set_title("1-D Gaussian (λ = 2): ideal's exact variance / target's", fontsize=9)
    print("\n## 4. steps: ideal's sliced W1 to the target (two modes, y between, lam = 2)\n")
    print("| steps | DDIM | DDPM | an exact sample |\n|---:|---:|---:|---:|")
    floors, table = [], {"ddim": [], "ddpm": []}
    for n in STEPS:
        cells = []
        for sampler in ("ddim", "ddpm"):
            result = run_toy2d(Toy2DExperiment(components, y, lam, modes=("ideal",), samples=samples, sampler=sampler,
                                               steps=n))
            stats = result.stats["ideal"]
            table[sampler].append((stats["distance"], stats["distance_ci95"]))
            cells.append(distance(stats))
        floors.append((result.floor["distance"], result.floor["distance_ci95"]))
        print(f"| {n} | {cells[0]} | {cells[1]} | {floors[-1][0]:.3f} ± {floors[-1][1]:.3f} |")
    for sampler, colour in (("ddim", "#1f77b4"), ("ddpm", "#d62728")):
        values = np.array(table[sampler])
        right.errorbar(STEPS, values[:, 0], yerr=values[:, 1], marker="o", color=colour, capsize=3,
                       label=f"{sampler.upper()}: ideal")
    floor = np.array(floors)
    right.fill_between(STEPS, floor[:, 0] - floor[:, 1], floor[:, 0] + floor[:, 1], color="0.8",
                       label="an exact sample (95 % interval)")
    right.set_xscale("log")
    right.set_xlabel("steps")
    right.set_ylabel("sliced W1 to the exact target")
    right.set_title(f"2-D mixture (two modes, y between, λ = 2): ideal, {samples} samples", fontsize=9)
    right.legend(fontsize=8, frameon=False)
    fig.savefig(out / "teaching-steps.png")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/images"))
    parser.add_argument("--samples", type=int, default=1000)
    args = parser.parse_args()
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    fig, table, _ = toy_comparison()
    fig.savefig(args.out / "teaching-1d.png")
    print("## 0. the 1-D tab at its defaults\n")
    print(table)
    between(args.out, args.samples)
    raising_lambda(args.out, args.samples)
    jacobian(args.out, args.samples)
    steps(args.out, args.samples)


if __name__ == "__main__":
    main()
