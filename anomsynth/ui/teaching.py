"""The teaching tab: every guidance mode on the analytic 1-D Gaussian, against the exact target.

Prior q(x) = N(m, s^2); guidance r_sim(x, y) = exp(-lam (x - y)^2); the true guided target
q(x) r_sim(x, y) is Gaussian again (:func:`anomsynth.diffusion.analytic.guided_target`). The
sampler runs with the closed-form denoiser of the prior, so no network error enters; two errors
are left, and the tab shows them apart: the sampler's own (finite steps: even the exact
guidance, `ideal`, misses the target's variance, in closed form by
:func:`anomsynth.diffusion.toy.scalar_moments`) and each guidance mode's (read against both the
target and that baseline). All modes share the seed (the same noise), and each run is small
(hundreds of samples, tens of steps) so the tab redraws quickly.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from anomsynth.diffusion.analytic import guided_target
from anomsynth.diffusion.guidance import GUIDANCE_MODES
from anomsynth.diffusion.noise_schedule import NoiseSchedule
from anomsynth.diffusion.toy import G_BOUND, ToyExperiment, first_divergence, run_toy, scalar_moments
from anomsynth.errors import AnomsynthError

MODES = ("ideal", "reverse", "reverse-approx", "forward", "mismatched", "none")
COLOURS = {"ideal": "#111111", "reverse": "#1f77b4", "reverse-approx": "#9467bd", "forward": "#ff7f0e",
           "mismatched": "#8c564b", "none": "#7f7f7f"}
Z95 = 1.959964
STEP_COUNTS = (5, 10, 20, 30, 50, 75, 100, 150, 200, 300, 500, 750, 1000)  # the sampler-error curve
EXPLANATION = """**Two errors, told apart.** The denoiser is exact here, but the sampler is not:
with a finite number of steps even `ideal` (the exact guidance, Eq. 3) misses the target's
variance — deterministic DDIM with the exact denoiser shrinks the variance at every finite step
count (each step is linear in x_t with a gain below the exact flow's), and an ancestral DDPM step
that uses mu0 in place of the full posterior does too. The right-hand plot gives `ideal`'s exact
variance over the target's against the number of steps (DDIM 50: 0.82 at λ = 2; DDPM every
timestep: 0.97); the table's row *ideal at these steps* is that baseline. The mean is right at
any step count. Read each mode's variance against the baseline, not against 1.

**When is reverse matching close to ideal?** The ideal guidance needs E[r(x0) | x_t]; reverse
timestep matching uses r(E[x0 | x_t]) instead. On this Gaussian the exact guidance is the
reverse one times 1 / (1 + 2·λ·Var(x0 | x_t)). For **weak guidance** (small λ) that factor is
≈ 1 and `reverse` lands where `ideal` does; for **strong guidance** it is far below 1 at the
noisy steps, so `reverse` pushes too hard and **overshoots toward the input y**, with a variance
below `ideal`'s. `forward` and `mismatched` compare x_t with the input at the wrong noise level:
they move the mean too little and shrink the variance (to zero with deterministic DDIM) at small
λ; at large λ (about 10 and above with 50 DDIM steps) each of their steps overshoots the last
and the run **diverges**: the table and the legend say at which step. **`reverse-approx`
overshoots** by a factor that follows in closed form: it uses g = −2λ(mu0 − y), the gradient with
respect to mu0, without the Jacobian of mu0(x_t) that `reverse` keeps. For this prior
mu0(x_t) = m + J_t·(x_t − √ᾱ_t·m) with J_t = √ᾱ_t·s² / (ᾱ_t·s² + 1 − ᾱ_t), and J_t < 1 at every
noisy step (0.12 at ᾱ_t = 0.5 for s = 0.3), so each of its steps is 1/J_t times `reverse`'s: far
past y. At t = T the ideal guidance is ≈ 0 (pure noise says nothing about x0): compare the modes'
|g| in the middle plot. A histogram that leaves the plot says how much of it is outside in the
legend. Every mean and variance in the table carries its 95 % sampling interval."""


def _normal_pdf(x: np.ndarray, mean: float, var: float) -> np.ndarray:
    return np.exp(-0.5 * (x - mean) ** 2 / var) / math.sqrt(2 * math.pi * var)


def divergence(run: dict) -> tuple[int, int] | None:
    """``(step, t)`` (step 1-based) at which a run diverged (:func:`anomsynth.diffusion.toy.first_divergence`
    of its per-step mean |g| and final samples); None if it did not."""
    return first_divergence(run["t"], run["grad"], run["samples"])


@functools.lru_cache(maxsize=64)
def sampler_baseline(prior_mean: float, prior_std: float, y: float, lam: float, sampler: str,
                     steps: int) -> tuple[float, float]:
    """The exact (mean, variance) of `ideal`'s final sample at ``steps`` (the sampler's own error)."""
    alpha_bar = tuple(NoiseSchedule.named("linear", 1000).alpha_bar.tolist())
    return scalar_moments(list(alpha_bar), prior_mean, prior_std, y, lam, sampler, steps)


@functools.lru_cache(maxsize=16)
def variance_curves(prior_mean: float, prior_std: float, y: float, lam: float) -> dict:
    """Per sampler, `ideal`'s exact variance over the target's and `none`'s over the prior's, at
    each of :data:`STEP_COUNTS`: ``{sampler: (ideal ratios, none ratios)}``."""
    _, target_var = (float(v) for v in guided_target([prior_mean], [prior_std], [y], lam))
    curves = {}
    for sampler in ("ddim", "ddpm"):
        ideal = [sampler_baseline(prior_mean, prior_std, y, lam, sampler, n)[1] / target_var for n in STEP_COUNTS]
        none = [sampler_baseline(prior_mean, prior_std, y, 0.0, sampler, n)[1] / prior_std**2 for n in STEP_COUNTS]
        curves[sampler] = (ideal, none)
    return curves


def steps_axis(ax, prior_mean, prior_std, y, lam, sampler, steps, sampled=None) -> None:
    """`ideal`'s exact variance / target's against steps (DDIM, DDPM; `none`'s / prior's dashed),
    the chosen setting marked, and ``sampled`` = (ratio, half-width) of this run's `ideal`."""
    curves = variance_curves(float(prior_mean), float(prior_std), float(y), float(lam))
    for name, colour in (("ddim", "#1f77b4"), ("ddpm", "#d62728")):
        ideal, none = curves[name]
        ax.plot(STEP_COUNTS, ideal, color=colour, lw=1.6, marker=".", label=f"{name.upper()}: ideal / target")
        ax.plot(STEP_COUNTS, none, color=colour, lw=1.0, ls="--", label=f"{name.upper()}: none / prior")
    exact = sampler_baseline(float(prior_mean), float(prior_std), float(y), float(lam), sampler, int(steps))[1]
    target_var = float(guided_target([prior_mean], [prior_std], [y], float(lam))[1][0])
    ax.plot([steps], [exact / target_var], "o", ms=8, mfc="none", mec="k",
            label=f"{sampler.upper()} {int(steps)}, exact")
    if sampled is not None:
        ax.errorbar([steps], [sampled[0]], yerr=[sampled[1]], fmt="x", color="k", ms=6, capsize=3,
                    label="this run's ideal (95 % CI)")
    ax.axhline(1.0, color="0.5", lw=0.8)
    ax.set_xscale("log")
    ax.set_ylim(0, 1.15)
    ax.set_xlabel("steps")
    ax.set_ylabel("variance ratio (1 = exact)")
    ax.set_title("the sampler's own error (exact, no sampling)", fontsize=10)
    ax.legend(fontsize=7, frameon=False, loc="lower right")


def _check(lam, prior_mean, prior_std, y, sampler, steps, samples, modes) -> None:
    """One-line AnomsynthError for any value the tab cannot run."""
    for name, value in (("λ", lam), ("the prior mean", prior_mean), ("the prior std", prior_std), ("y", y),
                        ("steps", steps), ("samples", samples)):
        if value is None or not np.isfinite(float(value)):
            raise AnomsynthError(f"{name} must be a finite number, got {value}")
    if not 100 <= int(samples) <= 20_000:
        raise AnomsynthError(f"samples must be between 100 and 20000, got {samples}")
    if float(lam) < 0:
        raise AnomsynthError(f"λ must be >= 0, got {lam}")
    if not float(prior_std) > 0:
        raise AnomsynthError(f"the prior's std must be positive, got {prior_std}")
    if not 1 <= int(steps) <= 1000:
        raise AnomsynthError(f"steps must be between 1 and 1000, got {steps}")
    if sampler not in ("ddim", "ddpm"):
        raise AnomsynthError(f"the sampler must be ddim or ddpm, got {sampler!r}")
    unknown = [m for m in modes if m not in GUIDANCE_MODES]
    if unknown:
        raise AnomsynthError(f"unknown guidance modes: {', '.join(unknown)}")


def sample_mode(mode: str, lam: float, prior_mean: float, prior_std: float, y: float, sampler: str,
                steps: int | None, samples: int, seed: int) -> dict:
    """One mode's samples ``(N,)`` and its mean |g| per step (with t) on the 1-D Gaussian."""
    t, grad = [], []

    def trace(record):
        t.append(record.t)
        grad.append(float(record.grad.abs().mean()))

    experiment = ToyExperiment(prior_mean=[float(prior_mean)], prior_std=[float(prior_std)], input=[float(y)],
                               lam=float(lam), guidance=mode, samples=samples, seed=seed, sampler=sampler,
                               steps=steps, evaluate_at="x_t")
    report = run_toy(experiment, return_samples=True, on_step=trace)
    return {"samples": report["samples_tensor"].reshape(-1).numpy(), "t": np.array(t), "grad": np.array(grad)}


def toy_comparison(lam: float = 2.0, prior_mean: float = 0.5, prior_std: float = 0.3, y: float = -0.5,
                   sampler: str = "ddim", steps: int = 50, samples: int = 1000, seed: int = 0, modes=MODES):
    """All ``modes`` with the same noise -> ``(Figure, markdown table, {mode: moments})``."""
    from matplotlib.figure import Figure

    _check(lam, prior_mean, prior_std, y, sampler, steps, samples, modes)
    target_m, target_v = (float(v) for v in guided_target([prior_mean], [prior_std], [y], float(lam)))
    with np.errstate(all="ignore"):
        runs = {m: sample_mode(m, lam, prior_mean, prior_std, y, sampler, int(steps) or None, int(samples),
                               int(seed)) for m in modes}
    prior_v = float(prior_std) ** 2
    spread = 4 * max(math.sqrt(prior_v), math.sqrt(target_v))
    lo = min(prior_mean, y, target_m) - spread
    hi = max(prior_mean, y, target_m) + spread
    grid = np.linspace(lo, hi, 400)

    fig = Figure(figsize=(14, 4.2), dpi=100)  # fixed margins: a layout engine costs more than the drawing
    left, right, steps_ax = fig.subplots(1, 3, width_ratios=[1.5, 1, 1],
                                         gridspec_kw={"left": 0.045, "right": 0.99, "bottom": 0.12, "top": 0.93,
                                                      "wspace": 0.2})
    left.fill_between(grid, _normal_pdf(grid, target_m, target_v), color="#d62728", alpha=0.18)
    left.plot(grid, _normal_pdf(grid, target_m, target_v), color="#d62728", lw=2.5, label="exact target")
    left.plot(grid, _normal_pdf(grid, float(prior_mean), prior_v), color="0.4", ls="--", lw=1.2, label="prior q(x)")
    base_m, base_v = sampler_baseline(float(prior_mean), float(prior_std), float(y), float(lam), sampler, int(steps))
    left.plot(grid, _normal_pdf(grid, base_m, base_v), color="k", ls=":", lw=1.3,
              label="ideal at these steps, exact (the sampler's baseline)")
    left.axvline(float(y), color="#2ca02c", lw=1.3, label=f"input y = {float(y):g}")
    moments = {}
    top = 2.2 * float(_normal_pdf(np.array([target_m]), target_m, target_v)[0])  # collapsed modes: clipped
    width = (hi - lo) / 50
    for mode, run in runs.items():
        values, colour = run["samples"], COLOURS.get(mode)
        diverged = divergence(run)
        if diverged is not None:
            moments[mode] = {"diverged": diverged}
            k = diverged[0]
            right.plot(run["t"][:k], np.clip(run["grad"][:k], 0, G_BOUND), color=colour, lw=1.5,
                       label=f"{mode}: diverged")
            right.plot(run["t"][k - 1:k], [G_BOUND], "x", color=colour, ms=8)
            left.plot([], [], color=colour, lw=1.5, label=f"{mode}: diverged at step {k} (t = {diverged[1]})")
            continue
        mean, var = float(values.mean()), float(values.var(ddof=1))
        inside = (values >= lo) & (values <= hi)
        outside = 1.0 - float(inside.mean())
        n = len(values)
        moments[mode] = {"mean": mean, "var": var, "se": math.sqrt(var / n), "outside": outside,
                         "mean_ci95": Z95 * math.sqrt(var / n), "var_ci95": Z95 * var * math.sqrt(2.0 / (n - 1))}
        heights, _, _ = left.hist(values[inside], bins=50, range=(lo, hi), histtype="step", lw=1.5, color=colour,
                                  weights=np.full(int(inside.sum()), 1.0 / (len(values) * width)))
        notes = []
        if outside > 0.005:
            notes.append(f"{100 * outside:.0f}% outside the plot, mean {mean:.3g}")
        if len(heights) and float(np.max(heights)) > top:
            notes.append("peak above the plot")
        left.plot([], [], color=colour, lw=1.5, label=mode + (f" ({'; '.join(notes)})" if notes else ""))
        right.plot(run["t"], run["grad"], color=colour, lw=1.5, label=mode)
    left.set_xlim(lo, hi)
    left.set_ylim(0, top)
    left.set_xlabel("x")
    left.set_ylabel("density")
    left.set_title(f"λ = {float(lam):g}, {sampler.upper()} {int(steps)} steps, {int(samples)} samples per mode",
                   fontsize=10)
    left.legend(fontsize=8, frameon=False, loc="upper left")
    right.set_xlabel("t (noise level; sampling runs right to left)")
    right.set_ylabel("mean |g|")
    right.set_yscale("symlog", linthresh=1e-3)
    right.set_xlim(1000, 0)
    right.set_title("guidance size against t", fontsize=10)

    none_m, none_v = sampler_baseline(float(prior_mean), float(prior_std), float(y), 0.0, sampler, int(steps))
    ideal = moments.get("ideal", {})
    steps_axis(steps_ax, prior_mean, prior_std, y, lam, sampler, steps,
               (ideal["var"] / target_v, ideal["var_ci95"] / target_v) if "var" in ideal else None)
    rows = ["| | mean (± 95 % CI) | variance (± 95 % CI) | mean − target | variance / target's "
            "| variance / its sampler's baseline |", "|---|---:|---:|---:|---:|---:|",
            f"| **exact target** | **{target_m:.3f}** | **{target_v:.4f}** | | 1 | |",
            f"| *ideal at these steps (exact: the sampler's own error)* | *{base_m:.3f}* | *{base_v:.4f}* | "
            f"*{base_m - target_m:+.3f}* | *{base_v / target_v:.2f}* | *1* |",
            f"| prior | {float(prior_mean):.3f} | {prior_v:.4f} | {float(prior_mean) - target_m:+.3f} | "
            f"{prior_v / target_v:.2f} | |",
            f"| *none at these steps (exact: the prior as this sampler draws it)* | *{none_m:.3f}* | *{none_v:.4f}* | "
            f"*{none_m - target_m:+.3f}* | *{none_v / target_v:.2f}* | *1* |"]
    for mode, m in moments.items():
        if "diverged" in m:
            step, t = m["diverged"]
            rows.append(f"| {mode} | **diverged** at step {step} (t = {t}): mean \\|g\\| past {G_BOUND:.0e} "
                        "or not finite | | | | |")
            continue
        rows.append(f"| {mode} | {m['mean']:.3f} ± {m['mean_ci95']:.3f} | {m['var']:.4f} ± {m['var_ci95']:.4f} | "
                    f"{m['mean'] - target_m:+.3f} | {m['var'] / target_v:.2f} | "
                    f"{m['var'] / (none_v if mode == 'none' else base_v):.2f} |")
    return fig, "\n".join(rows), {"target_mean": target_m, "target_var": target_v, "baseline_mean": base_m,
                                  "baseline_var": base_v, "none_baseline_var": none_v, **moments}
