"""The 2-D Gaussian-mixture world: its closed forms against Monte-Carlo estimates and against
the 1-D/2-D Gaussian model (a mixture of one component), and the experiment's summaries."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from anomsynth.diffusion.analytic import gaussian_denoiser, guided_target
from anomsynth.diffusion.edit_config import SamplerConfig
from anomsynth.diffusion.mixture2d import GaussianMixture, mixture_denoiser, projected_quantiles
from anomsynth.diffusion.noise_schedule import NoiseSchedule
from anomsynth.diffusion.sampler import run_sampler
from anomsynth.diffusion.toy2d import (
    MODES,
    PRESETS,
    Toy2DExperiment,
    directions,
    outside_share,
    report,
    run_toy2d,
    sliced_distance,
    summarise,
)
from anomsynth.errors import AnomsynthError

THREE = PRESETS["three modes, elongated"][0]  # correlated, unequal components
SCHEDULE = NoiseSchedule.named("linear", 1000)


def mixture(components=THREE) -> GaussianMixture:
    return GaussianMixture.from_components(components)


def prior_draws(n=400_000, seed=0):
    return mixture().sample(n, torch.Generator().manual_seed(seed))


def test_sample_moments_and_noisy_marginal_match_monte_carlo():
    prior = mixture()
    x0 = prior_draws()
    assert torch.allclose(x0.mean(0), prior.mean(), atol=0.01)
    assert torch.allclose(torch.cov(x0.T), prior.cov(), atol=0.01)
    a = 0.4
    xt = math.sqrt(a) * x0 + math.sqrt(1 - a) * torch.randn(x0.shape, generator=torch.Generator().manual_seed(1),
                                                            dtype=torch.float64)
    noisy = prior.noisy(a)
    assert torch.allclose(xt.mean(0), noisy.mean(), atol=0.01)
    assert torch.allclose(torch.cov(xt.T), noisy.cov(), atol=0.01)
    # the exact log density integrates the draws: its mean log-likelihood beats a Gaussian fit's
    fit = torch.distributions.MultivariateNormal(noisy.mean(), noisy.cov())
    assert float(noisy.log_pdf(xt[:20000]).mean()) > float(fit.log_prob(xt[:20000]).mean())


@pytest.mark.parametrize("index", [100, 400, 800])
def test_denoiser_and_expected_similarity_match_importance_sampling(index):
    """E[x0 | x_t] and log E[r(x0) | x_t] at fixed points, against prior draws weighted by
    N(x_t; sqrt(a) x0, (1 - a) I) (self-normalised importance sampling)."""
    prior, x0 = mixture(), prior_draws()
    network = mixture_denoiser(prior, SCHEDULE).network
    a = float(SCHEDULE.alpha_bar[index])
    points = torch.tensor([[-0.5, -0.3], [0.6, 0.2], [0.0, 0.7]], dtype=torch.float64) * math.sqrt(a)
    y, lam = torch.tensor([0.4, 0.1], dtype=torch.float64), 1.5
    log_w = -((points[:, None, :] - math.sqrt(a) * x0[None]) ** 2).sum(-1) / (2 * (1 - a))  # (P, N)
    w = torch.softmax(log_w, dim=1)
    assert float((1 / (w**2).sum(1)).min()) > 2000  # enough effective draws for the tolerances
    mc_mean = w @ x0
    assert torch.allclose(network.clean_estimate(points, index), mc_mean, atol=0.02)
    r = torch.exp(-lam * ((x0 - y) ** 2).sum(-1))
    mc_log_r = (w @ r).log()
    exact = network.log_expected_similarity(points, index, y.expand(3, 2), lam)
    assert torch.allclose(exact, mc_log_r, atol=0.03)


def test_ideal_guidance_is_the_gradient_of_the_log_expected_similarity():
    network = mixture_denoiser(mixture(), SCHEDULE).network
    y, lam = torch.tensor([[0.5, 0.4]], dtype=torch.float64).expand(5, 2), 3.0
    x = torch.randn(5, 2, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    for index in (50, 300, 700, 999):
        source = x.clone().requires_grad_(True)
        (grad,) = torch.autograd.grad(network.log_expected_similarity(source, index, y, lam).sum(), source)
        g = network.ideal_guidance(x, index, y, torch.full((5,), lam))
        assert torch.allclose(g, grad, rtol=1e-6, atol=1e-9)
    assert torch.allclose(network.ideal_guidance(x, -1, y, torch.full((5,), lam)), -2 * lam * (x - y))
    with pytest.raises(AnomsynthError, match="one lam"):
        network.ideal_guidance(x, 10, y, torch.tensor([1.0, 2.0, 1.0, 1.0, 1.0]))


def test_guided_target_matches_reweighted_prior_draws():
    prior, x0 = mixture(), prior_draws()
    y, lam = [0.5, 0.4], 3.0
    target = prior.guided(y, lam)
    w = torch.softmax(-lam * ((x0 - torch.tensor(y, dtype=torch.float64)) ** 2).sum(-1), dim=0)
    mean = w @ x0
    centred = x0 - mean
    cov = torch.einsum("n,ni,nj->ij", w, centred, centred)
    assert torch.allclose(mean, target.mean(), atol=0.01)
    assert torch.allclose(cov, target.cov(), atol=0.01)
    # which component each draw came from: the draws' own labels, reweighted
    labels = torch.multinomial(prior.weights, x0.shape[0], replacement=True, generator=torch.Generator().manual_seed(0))
    mass = torch.zeros(3, dtype=torch.float64).index_add_(0, labels, w)
    assert torch.allclose(mass, target.weights, atol=0.01)
    assert math.isclose(float(target.weights.sum()), 1.0)


def test_one_component_mixture_is_the_gaussian_model():
    """Denoiser, ideal guidance, guided target and a whole guided run equal the Gaussian model's."""
    mean, std = [0.5, -0.2], [0.3, 0.3]
    one = GaussianMixture.from_components([{"weight": 2.0, "mean": mean, "cov": [[0.09, 0], [0, 0.09]]}])
    assert one.weights.tolist() == [1.0]
    y, lam = [-0.5, 0.4], 2.0
    target_mean, target_var = guided_target(mean, std, y, lam)
    target = one.guided(y, lam)
    assert torch.allclose(target.means[0], target_mean)
    assert torch.allclose(target.covs[0], torch.diag(target_var))
    mix, gauss = mixture_denoiser(one, SCHEDULE), gaussian_denoiser(mean, std, SCHEDULE)
    x = torch.randn(64, 2, generator=torch.Generator().manual_seed(3))
    yy = torch.tensor([y]).expand(64, 2)
    for index in (0, 250, 999):
        i = torch.full((64,), index)
        assert torch.allclose(mix(x, i), gauss(x, i), rtol=1e-4, atol=1e-4)  # float32 at t = 1
        lam_b = torch.full((64,), lam)
        assert torch.allclose(mix.network.ideal_guidance(x, index, yy, lam_b),
                              gauss.network.ideal_guidance(x, index, yy, lam_b), atol=1e-5)
    for mode in MODES:
        config = SamplerConfig(guidance=mode, lam=lam, sampler="ddim", steps=20)
        a = run_sampler(mix, yy.contiguous(), config, 0).images
        b = run_sampler(gauss, yy.contiguous(), config, 0).images
        assert torch.allclose(a, b, atol=1e-4), mode


def test_bad_mixtures_get_one_line_errors():
    good = {"weight": 1, "mean": [0, 0], "cov": [[1, 0], [0, 1]]}
    cases = [([], "non-empty list"), ([{"weight": 1}], "keys weight, mean and cov"),
             ([{**good, "weight": -1}], "weight must be a positive"),
             ([{**good, "cov": [[1, 0.5], [0, 1]]}], "symmetric"),
             ([{**good, "cov": [[1, 2], [2, 1]]}], "positive definite"),
             ([{**good, "mean": [0, 0, 0]}], "D x D"),
             ([{**good, "mean": ["a", 0]}], "must be numbers")]
    for components, message in cases:
        with pytest.raises(AnomsynthError, match=message) as error:
            GaussianMixture.from_components(components)
        assert "\n" not in str(error.value)


def test_projected_quantiles_and_the_sliced_distance_floor():
    target = mixture()
    u = directions(2)
    q = projected_quantiles(target, u, 2000)
    draws = target.sample(200_000, torch.Generator().manual_seed(4))
    levels = (torch.arange(2000, dtype=torch.float64)[100::200] + 0.5) / 2000  # 2.5 % ... 97.5 %
    empirical = torch.quantile((draws @ u.T)[:, :3].T, levels, dim=1).T
    assert torch.allclose(q[:3, 100::200], empirical, atol=0.01)
    exact_sample = target.sample(1000, torch.Generator().manual_seed(5))
    d, ci = sliced_distance(exact_sample, target)
    assert 0 < d < 0.05 and 0 < ci < 0.05
    shifted, _ = sliced_distance(exact_sample + torch.tensor([0.3, 0.0], dtype=torch.float64), target)
    assert shifted > d + 0.1  # a shift of 0.3 along x: |cos| averages 2/pi over the directions
    stats = summarise(exact_sample.numpy(), target)
    assert np.allclose(stats["component_mass"], target.weights.numpy(), atol=0.06)
    big = target.sample(100_000, torch.Generator().manual_seed(6))
    assert float(outside_share(big, target).mean()) < 0.001  # at most 0.1 % by construction
    far = torch.tensor([[0.0, 5.0], [3.0, 3.0]], dtype=torch.float64)
    assert outside_share(far, target).tolist() == [1.0, 1.0]
    assert all(c > 0 for c in stats["component_mass_ci95"])


def test_the_guidance_modes_differ_on_two_modes_and_ideal_lands_on_the_target():
    components, y, lam, _ = PRESETS["two modes, y between"]
    result = run_toy2d(Toy2DExperiment(components, y, lam, samples=1000, steps=50))
    out = report(result)
    target_weights = [c["weight"] for c in out["target"]["components"]]
    ideal, reverse, none = (out["modes"][m] for m in ("ideal", "reverse", "none"))
    # ideal: mass per component within its interval (widened for DDIM's own error), close in distance
    assert all(abs(a - b) < 3 * c + 0.03 for a, b, c in zip(ideal["component_mass"], target_weights,
                                                                  ideal["component_mass_ci95"]))
    assert ideal["distance"] < out["distance_floor"]["distance"] + 3 * ideal["distance_ci95"] + 0.02
    # reverse puts (nearly) all mass on the mode nearer y; none keeps the prior's weights
    assert reverse["component_mass"][1] > 0.95 > target_weights[1] + 0.2
    assert abs(none["component_mass"][0] - 0.6) < 0.08
    assert reverse["distance"] > ideal["distance"] + 5 * (reverse["distance_ci95"] + ideal["distance_ci95"])


def test_off_the_data_reverse_approx_leaves_the_target_and_ideal_does_not():
    components, y, lam, _ = PRESETS["y off the data"]
    result = run_toy2d(Toy2DExperiment(components, y, lam, modes=("ideal", "reverse", "reverse-approx"), samples=500,
                                       steps=50))
    outside = {m: s["outside_target"] for m, s in result.stats.items()}
    assert outside["reverse-approx"] > 0.99 and outside["ideal"] < 0.02 and result.floor["outside_target"] < 0.01
    assert outside["reverse"] > outside["ideal"] + 0.1  # the streak between the modes
    assert abs(result.stats["reverse"]["component_mass"][0] - 0.5) < 0.1  # which the masses alone do not show


def test_forward_matching_diverges_at_large_lam_and_is_labelled():
    components, y, _, _ = PRESETS["two modes, y between"]
    result = run_toy2d(Toy2DExperiment(components, y, 15.0, modes=("ideal", "forward"), samples=200, steps=50))
    assert result.stats["forward"]["diverged"]["step"] >= 1
    assert result.stats["ideal"]["diverged"] is None
    assert set(report(result)["modes"]["forward"]) == {"diverged"}


def test_experiment_checks_its_values():
    components = PRESETS["two modes, y between"][0]
    for kwargs, message in [({"input": [0.0]}, "needs 2 finite"), ({"lam": -1.0}, "lam must be"),
                            ({"samples": 5}, "samples must be"), ({"modes": ("sideways",)}, "unknown guidance")]:
        with pytest.raises(AnomsynthError, match=message):
            run_toy2d(Toy2DExperiment(components, **{"input": [0.0, 0.0], **kwargs}))
