"""The teaching tab: every guidance mode on the analytic 1-D Gaussian, against the exact target.

Prior q(x) = N(m, s^2); guidance r_sim(x, y) = exp(-lam (x - y)^2); the true guided target
q(x) r_sim(x, y) is Gaussian again (:func:`anomsynth.diffusion.analytic.guided_target`). The
sampler runs with the closed-form denoiser of the prior, so any gap between a mode's samples and
the target is the guidance mode's own error, not a network's. All modes share the seed (the same
noise), and each run is small (hundreds of samples, tens of steps) so the tab redraws quickly.
"""

from __future__ import annotations

import math

import numpy as np

from anomsynth.diffusion.analytic import guided_target
from anomsynth.diffusion.guidance import GUIDANCE_MODES
from anomsynth.diffusion.toy import ToyExperiment, run_toy
from anomsynth.errors import AnomsynthError

MODES = ("ideal", "reverse", "reverse-approx", "forward", "mismatched", "none")
COLOURS = {"ideal": "#111111", "reverse": "#1f77b4", "reverse-approx": "#9467bd", "forward": "#ff7f0e",
           "mismatched": "#8c564b", "none": "#7f7f7f"}
EXPLANATION = """**When is reverse matching close to ideal?** The ideal guidance (Eq. 3) needs
E[r(x0) | x_t]; reverse timestep matching uses r(E[x0 | x_t]) instead. On this Gaussian the
exact guidance is the reverse one times 1 / (1 + 2·λ·Var(x0 | x_t)). For **weak guidance**
(small λ) that factor is ≈ 1 and `reverse` lands on the target; for **strong guidance** it is
far below 1 at the noisy steps, so `reverse` pushes too hard and **overshoots toward the input y**,
with a **variance that is too small**. `forward` and `mismatched` compare x_t with the input at
the wrong noise level: they move the mean too little and shrink the variance (to zero with
deterministic DDIM) at small λ; at large λ (about 10 and above with 50 DDIM steps) each of their
steps overshoots the last and the run **diverges**: the table and the legend say at which step.
**`reverse-approx` overshoots** by a factor that follows in closed form: it uses
g = −2λ(mu0 − y), the gradient with respect to mu0, without the Jacobian of mu0(x_t) that `reverse`
keeps. For this prior mu0(x_t) = m + J_t·(x_t − √ᾱ_t·m) with
J_t = √ᾱ_t·s² / (ᾱ_t·s² + 1 − ᾱ_t), and J_t < 1 at every noisy step (0.12 at ᾱ_t = 0.5 for
s = 0.3), so each of its steps is 1/J_t times `reverse`'s: far past y. At t = T the ideal
guidance is ≈ 0 (pure noise says nothing about x0): compare the modes' |g| on the right.
`ideal` on the target shows the sampler itself is exact; try DDPM with fewer steps than T to
see a sampler's own bias (even `ideal` then misses). A histogram that leaves the plot says how
much of it is outside in the legend."""
G_BOUND = 1e6  # mean |g| past this (or non-finite): the run diverged (a converging run stays below ~1e3 here)


def _normal_pdf(x: np.ndarray, mean: float, var: float) -> np.ndarray:
    return np.exp(-0.5 * (x - mean) ** 2 / var) / math.sqrt(2 * math.pi * var)


def divergence(run: dict) -> tuple[int, int] | None:
    """``(step, t)`` (step 1-based) at which a run diverged: its mean |g| non-finite or past
    :data:`G_BOUND`, or (no such step) its samples non-finite at the end; None if it did not."""
    grad = np.asarray(run["grad"], dtype=np.float64)
    bad = ~np.isfinite(grad) | (np.abs(grad) > G_BOUND)
    if bad.any():
        k = int(np.argmax(bad))
        return k + 1, int(run["t"][k])
    if not np.isfinite(run["samples"]).all() or np.abs(run["samples"]).max(initial=0) > G_BOUND:
        return len(grad), int(run["t"][-1]) if len(grad) else 0
    return None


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

    fig = Figure(figsize=(11, 4.2), dpi=100, layout="constrained")
    left, right = fig.subplots(1, 2, width_ratios=[1.5, 1])
    left.fill_between(grid, _normal_pdf(grid, target_m, target_v), color="#d62728", alpha=0.18)
    left.plot(grid, _normal_pdf(grid, target_m, target_v), color="#d62728", lw=2.5, label="exact target")
    left.plot(grid, _normal_pdf(grid, float(prior_mean), prior_v), color="0.4", ls="--", lw=1.2, label="prior q(x)")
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
        moments[mode] = {"mean": mean, "var": var, "se": math.sqrt(var / len(values)), "outside": outside}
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

    rows = ["| | mean | variance | mean − target | variance / target's |", "|---|---:|---:|---:|---:|",
            f"| **exact target** | **{target_m:.3f}** | **{target_v:.4f}** | | |",
            f"| prior | {float(prior_mean):.3f} | {prior_v:.4f} | {float(prior_mean) - target_m:+.3f} | "
            f"{prior_v / target_v:.2f} |"]
    for mode, m in moments.items():
        if "diverged" in m:
            step, t = m["diverged"]
            rows.append(f"| {mode} | **diverged** at step {step} (t = {t}): mean \\|g\\| past {G_BOUND:.0e} "
                        "or not finite | | | |")
            continue
        rows.append(f"| {mode} | {m['mean']:.3f} ± {m['se']:.3f} | {m['var']:.4f} | {m['mean'] - target_m:+.3f} | "
                    f"{m['var'] / target_v:.2f} |")
    return fig, "\n".join(rows), {"target_mean": target_m, "target_var": target_v, **moments}
