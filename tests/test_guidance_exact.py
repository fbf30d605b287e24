"""Guidance against closed forms on the analytic Gaussian model.

1. Ideal guidance lands on the exact target mean (3 standard errors) for every sampler x
   evaluation point, or the combination is refused (the two biased ones: DDIM with g at the
   mean gives 0.189, respaced DDPM 0.300, against 0.235).
2. Each mode's g equals its hand-computed closed form (sign and scale), at the right point and
   noise level, and the sampler applies it with the right weight.
"""

import math

import pytest
import torch

from anomsynth.diffusion.analytic import gaussian_denoiser
from anomsynth.diffusion.edit_config import EditConfig, SamplerConfig
from anomsynth.diffusion.guidance import Guidance, get_guidance
from anomsynth.diffusion.noise_schedule import alpha_bar_at
from anomsynth.diffusion.sampler import guided_steps
from anomsynth.diffusion.toy import SHARED_SETTINGS, ToyExperiment, run_toy
from anomsynth.errors import AnomsynthError

PROBLEM = dict(prior_mean=[0.5], prior_std=[0.3], input=[-0.5], lam=2.0, samples=4000, seed=0)
SAMPLERS = {"ddpm-every": dict(sampler="ddpm", steps=None), "ddpm-50": dict(sampler="ddpm", steps=50),
            "ddim-50": dict(sampler="ddim", steps=50)}
ALLOWED = {("ddpm-every", "x_t"), ("ddpm-every", "mean"), ("ddpm-50", "x_t"), ("ddim-50", "x_t")}


def assert_on_target(report):
    error = abs(report["sample_mean"] - report["target_mean"])
    assert error < 3 * report["mean_standard_error"], report
    assert abs(report["target_mean"] - 0.5) > 0.2  # the guidance really had to move it


@pytest.mark.slow
@pytest.mark.parametrize("evaluate_at", ["x_t", "mean"])
@pytest.mark.parametrize("name", list(SAMPLERS))
def test_ideal_guidance_hits_the_target_or_is_refused(name, evaluate_at):
    experiment = ToyExperiment(guidance="ideal", evaluate_at=evaluate_at, **SAMPLERS[name], **PROBLEM)
    if (name, evaluate_at) not in ALLOWED:
        with pytest.raises(AnomsynthError, match=r"misses the target, so it is refused; valid: evaluate_at='x_t'"):
            run_toy(experiment)
        return
    assert_on_target(run_toy(experiment))


@pytest.mark.slow
@pytest.mark.parametrize("sampler", ["ddim", "ddpm"])
def test_the_defaults_hit_the_target(sampler):
    """EditConfig's defaults (DDIM: 50 steps, DDPM: every timestep; g at x_t), shared by the toy."""
    assert {k: getattr(ToyExperiment([0], [1], [0], 1.0), k) for k in SHARED_SETTINGS} == \
        {k: getattr(EditConfig(), k) for k in SHARED_SETTINGS}
    report = run_toy(ToyExperiment(guidance="ideal", sampler=sampler, **PROBLEM))
    assert report["steps"] == (50 if sampler == "ddim" else 1000)
    assert_on_target(report)


# --- each mode's g by hand ------------------------------------------------------------------------

MEAN, STD = torch.tensor([0.5, -0.2]), torch.tensor([0.3, 0.6])


def closed_form(mode, x, index, y, lam, schedule):
    """g of ``mode`` at (x, index) for N(MEAN, STD^2) data: mu0(x) = m + k (x - sqrt(a) m) is linear."""
    a = float(alpha_bar_at(schedule, index))
    s2 = STD**2
    k = math.sqrt(a) * s2 / (a * s2 + 1 - a)
    mu0 = MEAN + k * (x - math.sqrt(a) * MEAN)
    v = s2 * (1 - a) / (a * s2 + 1 - a)
    lam = lam[:, None]
    return {
        "reverse": -2 * lam * k * (mu0 - y),  # d/dx of -lam (mu0(x) - y)^2, d mu0 / dx = k
        "reverse-approx": -2 * lam * (mu0 - y),
        "forward": -2 * lam * (x - math.sqrt(a) * y),
        "mismatched": -2 * lam * (x - y),
        "ideal": -2 * lam * k * (mu0 - y) / (1 + 2 * lam * v),
    }[mode]


MODES = ["reverse", "reverse-approx", "forward", "mismatched", "ideal"]


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("index", [950, 300, 5])
def test_each_mode_matches_its_closed_form(mode, index):
    denoiser = gaussian_denoiser(MEAN, STD)
    x = torch.randn(6, 2, generator=torch.Generator().manual_seed(index))
    y = torch.tensor([-0.5, 0.4]).expand(6, 2)
    lam = torch.tensor([2.0, 0.5, 1.0, 3.0, 0.1, 5.0])
    expected = closed_form(mode, x, index, y, lam, denoiser.schedule)
    guidance = Guidance(get_guidance(mode), denoiser, y, lam)
    torch.testing.assert_close(guidance.grad(x, index), expected, atol=1e-5, rtol=1e-4)
    with torch.set_grad_enabled(guidance.needs_graph):  # as the sampler calls it: with the step's forward
        source = x.clone().requires_grad_(guidance.needs_graph)
        prediction = denoiser.predict(source, index)
    torch.testing.assert_close(guidance.grad(source, index, prediction), expected, atol=1e-5, rtol=1e-4)


def _run(mode, **settings):
    denoiser = gaussian_denoiser(MEAN, STD)
    y = torch.tensor([-0.5, 0.4]).expand(4, 2).contiguous()
    config = SamplerConfig(guidance=mode, lam=2.0, **settings)
    return denoiser, y, list(guided_steps(denoiser, y, config, [0, 1, 2, 3]))


@pytest.mark.parametrize("mode", MODES)
def test_ddim_applies_g_at_x_t_as_a_score_correction(mode):
    """record.grad = closed form at (x_t, i); x_next = unguided DDIM update + c g, c by hand."""
    denoiser, y, records = _run(mode, sampler="ddim", steps=10)
    lam = torch.full((4,), 2.0)
    for r in records[:-1]:
        torch.testing.assert_close(r.grad, closed_form(mode, r.x_t, r.index, y, lam, denoiser.schedule),
                                   atol=1e-5, rtol=1e-4)
        a_i, a_j = (float(alpha_bar_at(denoiser.schedule, n)) for n in (r.index, r.next_index))
        eps = (r.x_t - math.sqrt(a_i) * r.x0_hat) / math.sqrt(1 - a_i)
        unguided = math.sqrt(a_j) * r.x0_hat + math.sqrt(1 - a_j) * eps
        c = math.sqrt(a_j) * (1 - a_i) / math.sqrt(a_i) - math.sqrt(1 - a_j) * math.sqrt(1 - a_i)
        assert r.shift_scale == pytest.approx(c)
        torch.testing.assert_close(r.x_next, unguided + c * r.grad, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("mode", MODES)
def test_ddpm_at_the_mean_evaluates_g_at_the_posterior_mean_and_level_j(mode):
    """The authors' rule: g at (mu, j), mu = posterior mean of the step; weight Sigma."""
    denoiser, y, records = _run(mode, sampler="ddpm", t_start=30, evaluate_at="mean")
    lam = torch.full((4,), 2.0)
    assert len(records) == 30
    for r in records[::7]:
        a_i, a_j = (float(alpha_bar_at(denoiser.schedule, n)) for n in (r.index, r.next_index))
        beta = 1 - a_i / a_j
        mean = math.sqrt(a_j) * beta / (1 - a_i) * r.x0_hat + math.sqrt(1 - beta) * (1 - a_j) / (1 - a_i) * r.x_t
        torch.testing.assert_close(r.grad, closed_form(mode, mean, r.next_index, y, lam, denoiser.schedule),
                                   atol=1e-5, rtol=1e-4)
        assert r.shift_scale == pytest.approx(beta * (1 - a_j) / (1 - a_i))
