"""Exact mean and variance of the guided samplers on the analytic Gaussian model, without sampling.

Run:  python experiments/toy_moments.py [--timesteps 1000]

With 1-D Gaussian data, the optimal denoiser and the ideal guidance, every reverse step is affine
in x plus Gaussian noise, x_j = P x_i + Q + s z, so the mean and variance of the final sample
follow exactly from m' = P m + Q, v' = P^2 v + s^2 (x_T ~ N(0, 1)). This is an independent
(numpy, scalar) restatement of the step rules in anomsynth/diffusion/reverse_steps.py and sampler.py,
including the two refused ones. Prior N(0.5, 0.3^2), y = -0.5, lam = 2 by default (the toy in docs/engine.md).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from anomsynth.diffusion.noise_schedule import NoiseSchedule  # noqa: E402
from anomsynth.diffusion.sampler import timestep_indices  # noqa: E402

M, S, Y, LAM = 0.5, 0.3, -0.5, 2.0


def posterior(a: float) -> tuple[float, float, float]:
    """mu0(x) = k x + b and Var[x0 | x] at alpha_bar a."""
    k = math.sqrt(a) * S**2 / (a * S**2 + 1 - a)
    return k, M - k * math.sqrt(a) * M, S**2 * (1 - a) / (a * S**2 + 1 - a)


def ideal_guidance(a: float, lam: float) -> tuple[float, float]:
    """g*(x) = -2 lam k (mu0(x) - y) / (1 + 2 lam v) = slope x + intercept."""
    k, b, v = posterior(a)
    c = -2 * lam * k / (1 + 2 * lam * v)
    return c * k, c * (b - Y)


def final_moments(
    alpha_bar: list[float], sampler: str, steps: int | None, rule: str, lam: float
) -> tuple[float, float]:
    """(mean, variance) of the final sample; rule: 'x_t' (score correction), 'mean' (the
    authors': mu + Sigma g_j(mu)) or 'mean-at-i' (the former DDIM rule: g_j(mu) as a correction at i)."""
    a_of = lambda n: 1.0 if n < 0 else alpha_bar[n]  # noqa: E731
    indices = timestep_indices(len(alpha_bar) - 1, steps)
    m, v = 0.0, 1.0
    for n, i in enumerate(indices):
        j = indices[n + 1] if n + 1 < len(indices) else -1
        a_i, a_j = a_of(i), a_of(j)
        k, b, _ = posterior(a_i)
        if sampler == "ddpm":
            beta = 1 - a_i / a_j
            c_x0, c_xt = math.sqrt(a_j) * beta / (1 - a_i), math.sqrt(1 - beta) * (1 - a_j) / (1 - a_i)
            sigma2 = beta * (1 - a_j) / (1 - a_i) if j >= 0 else 0.0
            p, q = c_x0 * k + c_xt, c_x0 * b  # posterior mean = p x + q
            shift = math.sqrt(a_j / a_i) * beta  # score-correction weight on g
        else:  # DDIM, eta = 0
            d = math.sqrt(1 - a_j)
            p = math.sqrt(a_j) * k + d * (1 - math.sqrt(a_i) * k) / math.sqrt(1 - a_i)
            q = math.sqrt(a_j) * b - d * math.sqrt(a_i) * b / math.sqrt(1 - a_i)
            sigma2 = 0.0
            shift = math.sqrt(a_j) * (1 - a_i) / math.sqrt(a_i) - d * math.sqrt(1 - a_i)
        if rule == "x_t":
            gs, gi = ideal_guidance(a_i, lam)
            p, q = p + shift * gs, q + shift * gi
        else:  # g at the deterministic update (level j), weighted by Sigma (DDPM) or c (DDIM, at level i)
            gs, gi = ideal_guidance(a_j, lam)
            weight = sigma2 if sampler == "ddpm" else shift
            p, q = p + weight * gs * p, q + weight * (gs * q + gi)
        m, v = p * m + q, p**2 * v + sigma2
    return m, v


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


if __name__ == "__main__":
    main()
