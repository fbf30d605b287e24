"""The teaching tab: the analytic 1-D Gaussian experiment of the engine, drawn with matplotlib.

Prior q(x) = N(m, s^2); guidance r_sim(x, y) = exp(-lam (x - y)^2); the true guided target
q(x) r_sim(x, y) is Gaussian again (:func:`anomsynth.diffusion.analytic.guided_target`). The
sampler runs with the closed-form denoiser of the prior, so any gap between the histogram and the
target curve is the guidance mode's own error, not a network's.
"""

from __future__ import annotations

import math

import numpy as np

from anomsynth.diffusion.toy import ToyExperiment, run_toy
from anomsynth.errors import AnomsynthError


def _normal_pdf(x: np.ndarray, mean: float, var: float) -> np.ndarray:
    return np.exp(-0.5 * (x - mean) ** 2 / var) / math.sqrt(2 * math.pi * var)


def toy_figure(guidance: str = "reverse", lam: float = 2.0, prior_mean: float = 0.0, prior_std: float = 0.5,
               y: float = 1.5, samples: int = 2000, sampler: str = "ddpm", steps: int | None = 100, seed: int = 0):
    """Run the toy and return ``(matplotlib Figure, markdown summary, report dict)``."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    if not 2 <= int(samples) <= 100_000:
        raise AnomsynthError(f"samples must be between 2 and 100000, got {samples}")
    if not np.isfinite(float(lam)) or float(lam) < 0:
        raise AnomsynthError(f"lam must be a finite number >= 0, got {lam}")
    experiment = ToyExperiment(prior_mean=[float(prior_mean)], prior_std=[float(prior_std)], input=[float(y)],
                               lam=float(lam), guidance=str(guidance), samples=int(samples), seed=int(seed),
                               sampler=str(sampler), steps=None if not steps else int(steps))
    report = run_toy(experiment, return_samples=True)
    values = report["samples_tensor"].reshape(-1).cpu().numpy()
    prior_m, prior_v = report["prior_mean"], report["prior_var"]
    target_m, target_v = report["target_mean"], report["target_var"]
    lo = min(prior_m - 4 * math.sqrt(prior_v), float(y) - 0.5, float(np.percentile(values, 0.5)))
    hi = max(prior_m + 4 * math.sqrt(prior_v), float(y) + 0.5, float(np.percentile(values, 99.5)))
    grid = np.linspace(lo, hi, 400)

    fig = Figure(figsize=(7.5, 4.0), dpi=100, layout="tight")
    ax = fig.add_subplot()
    ax.hist(np.clip(values, lo, hi), bins=60, range=(lo, hi), density=True, color="#7aa6d6", alpha=0.75,
            label=f"samples ({guidance}, {sampler.upper()})")
    ax.plot(grid, _normal_pdf(grid, prior_m, prior_v), color="0.35", ls="--", lw=1.6, label="prior q(x)")
    ax.plot(grid, _normal_pdf(grid, target_m, target_v), color="#d62728", lw=2.2,
            label="true target q(x)·exp(-λ(x-y)²)")
    ax.axvline(float(y), color="#2ca02c", lw=1.5, label=f"input y = {float(y):g}")
    ax.set_xlim(lo, hi)
    ax.set_xlabel("x")
    ax.set_ylabel("density")
    ax.set_title(f"λ = {float(lam):g}: sample mean {report['sample_mean']:.3f} vs target {target_m:.3f}")
    ax.legend(loc="upper left", fontsize=8, frameon=False)

    error = abs(report["sample_mean"] - target_m) / max(report["mean_standard_error"], 1e-12)
    text = (f"| | mean | variance |\n|---|---|---|\n"
            f"| prior | {prior_m:.3f} | {prior_v:.3f} |\n"
            f"| true target | {target_m:.3f} | {target_v:.3f} |\n"
            f"| samples ({int(samples)}) | {report['sample_mean']:.3f} ± {report['mean_standard_error']:.3f} | "
            f"{report['sample_var']:.3f} ± {report['var_standard_error']:.3f} |\n\n"
            f"The sample mean is **{error:.1f} standard errors** from the true target's. "
            f"Mean |guidance| at t = T: {report['mean_abs_guidance_at_T']:.3g} "
            f"(the exact guidance is ≈ 0 at t = T; reverse timestep matching nearly so, the baselines are not).")
    return fig, text, report
