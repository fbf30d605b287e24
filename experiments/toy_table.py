"""Where each guidance mode lands against the exact target on the analytic Gaussian model.

Run:  python experiments/toy_table.py [--samples 4000]

Prior N(0.5, 0.3^2), input y = -0.5, r_sim = exp(-lam (x - y)^2); target = the exact posterior.
Prints markdown tables (sample mean / variance per mode, sampler and lam); for ``ideal`` also how
many standard errors its mean is from the target.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from anomsynth.diffusion.toy import ToyExperiment, run_toy  # noqa: E402

MODES = ("ideal", "reverse", "reverse-approx", "forward", "mismatched", "none")
SAMPLERS = (
    (
        "DDPM, every timestep (T=1000), at the mean (the authors' rule)",
        dict(sampler="ddpm", steps=None, evaluate_at="mean"),
    ),
    ("DDPM, every timestep (T=1000), at x_t (score correction)", dict(sampler="ddpm", steps=None, evaluate_at="x_t")),
    (
        "DDIM, 50 steps, eta=0, at x_t (the library's default)",
        dict(sampler="ddim", steps=50, eta=0.0, evaluate_at="x_t"),
    ),
)


def cell(report: dict, with_z: bool) -> str:
    text = f"{report['sample_mean']:.3f} / {report['sample_var']:.4f}"
    if with_z:
        z = (report["sample_mean"] - report["target_mean"]) / report["mean_standard_error"]
        text += f" ({z:+.1f} SE)"
    return text


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=4000)
    parser.add_argument("--lams", default="0.5,2,10")
    args = parser.parse_args()
    lams = [float(v) for v in args.lams.split(",")]
    for title, sampler in SAMPLERS:
        print(f"\n**{title}** — sample mean / variance (target in the first row)\n")
        print("| mode | " + " | ".join(f"lam = {lam:g}" for lam in lams) + " |")
        print("|---|" + "---:|" * len(lams))
        reports = {mode: [run_toy(ToyExperiment([0.5], [0.3], [-0.5], lam, mode, args.samples, 0, **sampler))
                          for lam in lams] for mode in MODES}
        first = reports["ideal"]
        print("| *target* | " + " | ".join(f"*{r['target_mean']:.3f} / {r['target_var']:.4f}*" for r in first) + " |")
        for mode in MODES:
            print(f"| {mode} | " + " | ".join(cell(r, mode == "ideal") for r in reports[mode]) + " |")
    print(f"\n{args.samples} samples per cell; standard error of a mean about "
          f"{(0.09 / args.samples) ** 0.5:.3f}.")


if __name__ == "__main__":
    main()
