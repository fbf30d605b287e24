"""Exact mean and variance of the guided samplers on the analytic Gaussian model, without sampling.

Run:  python experiments/toy_moments.py [--timesteps 1000] [--lam 2]

With 1-D Gaussian data, the optimal denoiser and the ideal guidance, every reverse step is affine
in x plus Gaussian noise, x_j = P x_i + Q + s z, so the mean and variance of the final sample
follow exactly from m' = P m + Q, v' = P^2 v + s^2 (x_T ~ N(0, 1)):
:func:`anomsynth.diffusion.toy.scalar_moments` (the step rules in plain floats, tested against the
library's own steps), including the two refused rules. Prints two tables: each rule's exact mean
and variance, and `ideal`'s variance over the target's (the sampler's own error) against the
number of steps, for DDIM and DDPM, with `none`'s over the prior's. Prior N(0.5, 0.3^2),
y = -0.5, lam = 2 by default (the toy in docs/engine.md).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from anomsynth.diffusion.noise_schedule import NoiseSchedule  # noqa: E402
from anomsynth.diffusion.toy import scalar_moments  # noqa: E402

M, S, Y, LAM = 0.5, 0.3, -0.5, 2.0
STEP_COUNTS = (10, 20, 50, 100, 200, 500, 1000)


def final_moments(alpha_bar: list[float], sampler: str, steps: int | None, rule: str,
                  lam: float) -> tuple[float, float]:
    """(mean, variance) of the final sample of the default problem (see scalar_moments)."""
    return scalar_moments(alpha_bar, M, S, Y, lam, sampler, steps, rule)


def step_table(alpha_bar: list[float], lam: float) -> list[str]:
    """Markdown rows: per step count, ideal's variance / target's and none's / prior's, DDIM and DDPM."""
    target_var = 1 / (1 / S**2 + 2 * lam)
    rows = ["| steps | DDIM: ideal / target | DDPM: ideal / target | DDIM: none / prior | DDPM: none / prior |",
            "|---:|---:|---:|---:|---:|"]
    for steps in STEP_COUNTS:
        cells = [scalar_moments(alpha_bar, M, S, Y, lam, s, steps)[1] / target_var for s in ("ddim", "ddpm")]
        cells += [scalar_moments(alpha_bar, M, S, Y, 0.0, s, steps)[1] / S**2 for s in ("ddim", "ddpm")]
        rows.append(f"| {steps} | " + " | ".join(f"{c:.3f}" for c in cells) + " |")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timesteps", type=int, default=1000)
    parser.add_argument("--lam", type=float, default=LAM)
    args = parser.parse_args()
    lam = args.lam
    alpha_bar = NoiseSchedule.named("linear", args.timesteps).alpha_bar.tolist()
    target_var = 1 / (1 / S**2 + 2 * lam)
    target_mean = target_var * (M / S**2 + 2 * lam * Y)
    print(f"T = {args.timesteps}, lam = {lam:g}; target mean {target_mean:.4f}, variance {target_var:.4f}; "
          f"standard error of a mean of 4000 samples {math.sqrt(target_var / 4000):.4f}\n")
    print("| sampler | steps | g evaluated at | exact mean | exact variance | bias / SE(4000) |")
    print("|---|---:|---|---:|---:|---:|")
    for sampler, steps, rule, label in (
        ("ddpm", None, "x_t", "x_t"), ("ddpm", 50, "x_t", "x_t"), ("ddim", 50, "x_t", "x_t"),
        ("ddpm", None, "mean", "mean (authors)"), ("ddpm", 50, "mean", "mean, respaced (refused)"),
        ("ddim", 50, "mean", "mean, former DDIM rule (refused)"),
    ):
        mean, var = final_moments(alpha_bar, sampler, steps, rule, lam)
        bias = (mean - target_mean) / math.sqrt(target_var / 4000)
        print(f"| {sampler} | {steps or 'every'} | {label} | {mean:.4f} | {var:.4f} | {bias:+.2f} |")
    print(f"\nThe sampler's own error: variance ratios at lam = {lam:g} (g at x_t; 1.000 is exact)\n")
    print("\n".join(step_table(alpha_bar, lam)))


if __name__ == "__main__":
    main()
