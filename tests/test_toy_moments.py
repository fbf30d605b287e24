"""The 1-D toy's sampler baseline: the exact moments of the library's steps, their scalar
restatement, Monte-Carlo runs, and the teaching tab's text and table that report them."""

from __future__ import annotations

import math
import re

import pytest

from anomsynth.diffusion.analytic import guided_target
from anomsynth.diffusion.noise_schedule import NoiseSchedule
from anomsynth.diffusion.toy import ToyExperiment, exact_moments, run_toy, scalar_moments

M, S, Y = 0.5, 0.3, -0.5
ALPHA_BAR = NoiseSchedule.named("linear", 1000).alpha_bar.tolist()


def target_var(lam: float) -> float:
    return float(guided_target([M], [S], [Y], lam)[1][0])


@pytest.mark.parametrize("sampler,steps", [("ddim", 10), ("ddim", 50), ("ddpm", 50), ("ddpm", None)])
@pytest.mark.parametrize("lam", [0.0, 2.0, 10.0])
def test_scalar_moments_restate_the_library_steps(sampler, steps, lam):
    exact = exact_moments(M, S, Y, lam, "ideal" if lam else "none", sampler, steps)
    scalar = scalar_moments(ALPHA_BAR, M, S, Y, lam, sampler, steps)
    assert scalar == pytest.approx(exact, rel=1e-5, abs=1e-7)  # the library runs the denoiser in float32


@pytest.mark.parametrize("mode", ["ideal", "reverse", "reverse-approx", "forward", "none"])
def test_exact_moments_match_sampling(mode):
    """Every mode's step is affine for Gaussian data: the propagated moments are the sampler's."""
    lam, n = 2.0, 4000
    report = run_toy(ToyExperiment([M], [S], [Y], lam, guidance=mode, samples=n, steps=50))
    mean, var = exact_moments(M, S, Y, lam, mode, "ddim", 50)
    assert abs(report["sample_mean"] - mean) < 4 * math.sqrt(var / n) + 1e-4
    assert abs(report["sample_var"] - var) < 4 * var * math.sqrt(2 / (n - 1)) + 1e-6


def test_ideal_misses_the_variance_at_finite_steps_and_converges():
    """The sampler's own error: the mean is right, the variance short, less so with more steps."""
    for sampler in ("ddim", "ddpm"):
        ratios = [scalar_moments(ALPHA_BAR, M, S, Y, 2.0, sampler, n)[1] / target_var(2.0) for n in (10, 50, 200, 1000)]
        assert ratios == sorted(ratios) and ratios[0] < 0.4 and 0.95 < ratios[-1] < 1.0, (sampler, ratios)
        mean = scalar_moments(ALPHA_BAR, M, S, Y, 2.0, sampler, 50)[0]
        assert abs(mean - float(guided_target([M], [S], [Y], 2.0)[0][0])) < 1e-3


def test_the_tab_states_the_numbers_its_plot_shows():
    from anomsynth.ui.teaching import EXPLANATION, sampler_baseline
    from anomsynth.ui.teaching_tab import TEACHING_INTRO

    ddim = sampler_baseline(M, S, Y, 2.0, "ddim", 50)[1] / target_var(2.0)
    ddpm = sampler_baseline(M, S, Y, 2.0, "ddpm", 1000)[1] / target_var(2.0)
    assert f"DDIM 50: {ddim:.2f} at λ = 2" in EXPLANATION
    assert f"DDPM every\ntimestep: {ddpm:.2f}" in EXPLANATION
    for text in (EXPLANATION, TEACHING_INTRO):  # the claims the figures contradict are gone
        flat = " ".join(text.split())
        assert "sampler itself is exact" not in flat and "only error left is the guidance" not in flat


def test_the_table_gives_intervals_and_the_sampler_baseline():
    from anomsynth.ui.teaching import MODES, toy_comparison

    fig, text, report = toy_comparison(lam=2.0, samples=600, steps=50)
    base = scalar_moments(ALPHA_BAR, M, S, Y, 2.0, "ddim", 50)
    assert report["baseline_var"] == pytest.approx(base[1])
    assert f"*{base[1]:.4f}*" in text and "ideal at these steps" in text
    for mode in MODES:
        row = next(line for line in text.splitlines() if line.startswith(f"| {mode} |"))
        assert len(re.findall(r"-?\d+\.\d+ ± \d+\.\d+", row)) == 2, row  # mean and variance, each ± its CI
    ideal = report["ideal"]
    assert abs(ideal["var"] - base[1]) < 2 * ideal["var_ci95"]  # the run agrees with its baseline
    assert ideal["var_ci95"] == pytest.approx(1.959964 * ideal["var"] * math.sqrt(2 / 599))
    steps_ax = fig.axes[2]
    assert "sampler's own error" in steps_ax.get_title()
    assert len(steps_ax.lines) >= 5  # 2 samplers x (ideal, none) and the chosen setting
