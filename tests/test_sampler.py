"""The samplers against diffusers' schedulers, the guidance modes, determinism, and failures."""

from dataclasses import replace

import pytest
import torch
from diffusers import DDIMScheduler, DDPMScheduler

from anomsynth.diffusion.analytic import gaussian_denoiser
from anomsynth.diffusion.denoiser import Prediction
from anomsynth.diffusion.edit_config import SamplerConfig, start_index
from anomsynth.diffusion.guidance import GUIDANCE_MODES, get_guidance, l2_gradient, lam_from_strength, penalty
from anomsynth.diffusion.loaders import load_model
from anomsynth.diffusion.noise_schedule import NoiseSchedule, alpha_bar_at
from anomsynth.diffusion.reverse_steps import DDIMStep, DDPMStep, make_step
from anomsynth.diffusion.sampler import guided_steps, run_sampler, timestep_indices
from anomsynth.diffusion.toy import ToyExperiment, run_toy
from anomsynth.errors import AnomsynthError


def _x0(x_t, eps, a):
    return (x_t - (1 - a) ** 0.5 * eps) / a**0.5


@pytest.mark.parametrize("inference_steps", [None, 50])
def test_ddpm_step_matches_diffusers(inference_steps):
    """Every timestep and respaced (diffusers' set_timesteps: beta = 1 - a_i / a_j)."""
    scheduler = DDPMScheduler(num_train_timesteps=1000, beta_schedule="linear", clip_sample=False)
    stride = 1
    if inference_steps:
        scheduler.set_timesteps(inference_steps)
        stride = 1000 // inference_steps
    ddpm = DDPMStep(NoiseSchedule(scheduler.betas.double()))
    torch.manual_seed(0)
    x_t, eps = torch.randn(2, 3, 4, 4), torch.randn(2, 3, 4, 4)
    for i in (999 if stride == 1 else 980, 500, 10 if stride == 1 else 0):
        reference = scheduler.step(eps, i, x_t, generator=torch.Generator().manual_seed(7)).prev_sample
        j = i - stride
        noise = torch.randn(x_t.shape, generator=torch.Generator().manual_seed(7)) if j >= 0 else None
        a_i = float(alpha_bar_at(ddpm.schedule, i))
        ours = ddpm.step(x_t, Prediction(_x0(x_t, eps, a_i), eps), i, max(j, -1), None, noise)
        torch.testing.assert_close(ours, reference, atol=2e-5, rtol=1e-5)


@pytest.mark.parametrize("eta", [0.0, 1.0])
def test_ddim_step_matches_diffusers(eta):
    scheduler = DDIMScheduler(
        num_train_timesteps=1000, beta_schedule="linear", clip_sample=False, set_alpha_to_one=True
    )
    scheduler.set_timesteps(50)
    ddim = DDIMStep(NoiseSchedule(scheduler.betas.double()), eta=eta)
    torch.manual_seed(0)
    x_t, eps = torch.randn(2, 3, 4, 4), torch.randn(2, 3, 4, 4)
    for k in (0, 25, 49):
        i = int(scheduler.timesteps[k])
        j = max(i - 1000 // 50, -1)
        reference = scheduler.step(eps, i, x_t, eta=eta, generator=torch.Generator().manual_seed(3)).prev_sample
        noise = torch.randn(x_t.shape, generator=torch.Generator().manual_seed(3)) if ddim.noise_std(i, j) > 0 else None
        a_i = float(alpha_bar_at(ddim.schedule, i))
        ours = ddim.step(x_t, Prediction(_x0(x_t, eps, a_i), eps), i, j, None, noise)
        torch.testing.assert_close(ours, reference, atol=2e-5, rtol=1e-5)


@pytest.mark.parametrize("sampler", ["ddpm", "ddim"])
def test_guided_step_is_the_diffusers_step_with_corrected_eps(sampler):
    """step(g) == diffusers' step with eps' = eps - sqrt(1 - a_i) g == unguided step + shift_scale * g."""
    cls = DDPMScheduler if sampler == "ddpm" else DDIMScheduler
    scheduler = cls(num_train_timesteps=1000, beta_schedule="linear", clip_sample=False)
    scheduler.set_timesteps(20)
    ours = make_step(sampler, NoiseSchedule(scheduler.betas.double()), clip_x0=False, eta=0.0)
    torch.manual_seed(0)
    x_t, eps, g = torch.randn(2, 3, 4, 4), torch.randn(2, 3, 4, 4), torch.randn(2, 3, 4, 4)
    for i in (950, 500, 100):
        j = i - 50
        a_i = float(alpha_bar_at(ours.schedule, i))
        noise = torch.randn(x_t.shape, generator=torch.Generator().manual_seed(5)) if ours.noise_std(i, j) > 0 else None
        corrected = eps - (1 - a_i) ** 0.5 * g
        reference = scheduler.step(corrected, i, x_t, generator=torch.Generator().manual_seed(5)).prev_sample
        guided = ours.step(x_t, Prediction(_x0(x_t, eps, a_i), eps), i, j, g, noise)
        torch.testing.assert_close(guided, reference, atol=1e-4, rtol=1e-4)
        unguided = ours.step(x_t, Prediction(_x0(x_t, eps, a_i), eps), i, j, None, noise)
        torch.testing.assert_close(guided, unguided + ours.shift_scale(i, j) * g, atol=1e-4, rtol=1e-4)
    if sampler == "ddpm":  # one step: the weight on g is about beta (Sigma-scaled guidance's size)
        assert ours.shift_scale(500, 499) == pytest.approx(float(ours.schedule.betas[500]), rel=0.02)


def test_clipping_bounds_the_corrected_clean_estimate():
    ddim = DDIMStep(NoiseSchedule.named("linear", 1000), clip_x0=True)
    x_t = torch.zeros(1, 4)
    prediction = Prediction(torch.zeros(1, 4), torch.zeros(1, 4))
    huge = torch.full((1, 4), 1e6)
    x0 = ddim.guided_x0(prediction, 999, huge)
    assert float(x0.max()) == 1.0
    assert torch.isfinite(ddim.step(x_t, prediction, 999, 979, huge)).all()


def test_timestep_indices():
    assert timestep_indices(9, None) == list(range(9, -1, -1))
    indices = timestep_indices(999, 50)
    assert len(indices) == 50 and indices[0] == 999 and indices[-1] == 0
    assert indices == sorted(indices, reverse=True)
    assert timestep_indices(3, 50) == [3, 2, 1, 0]


def test_start_index_is_one_rule_for_sampler_and_inpainter():
    assert start_index(None, 1000) == 999  # pure noise at T
    assert start_index(600, 1000) == 599 and start_index(1, 1000) == 0  # paper t 1..T -> index t - 1
    denoiser = gaussian_denoiser([0.5], [0.3], NoiseSchedule.named("linear", 50))
    for t_start in (None, 20):
        config = SamplerConfig(guidance="none", steps=5, t_start=t_start)
        assert next(guided_steps(denoiser, torch.zeros(1, 1), config, 0)).index == start_index(t_start, 50)


# --- the analytic Gaussian model ----------------------------------------------------------------

def toy(guidance, **kw):
    defaults = dict(prior_mean=[0.5], prior_std=[0.3], input=[-0.5], lam=2.0, guidance=guidance, samples=4000, seed=0,
                    sampler="ddpm", evaluate_at="mean")  # the authors' setting
    return run_toy(ToyExperiment(**{**defaults, **kw}))


def within(report, sigmas=3.0):
    return (abs(report["sample_mean"] - report["target_mean"]) < sigmas * report["mean_standard_error"]
            and abs(report["sample_var"] - report["target_var"]) < sigmas * report["var_standard_error"])


@pytest.mark.slow
def test_unguided_reproduces_the_prior():
    report = toy("none")
    assert abs(report["sample_mean"] - 0.5) < 3 * report["mean_standard_error"]
    assert abs(report["sample_var"] - 0.09) < 3 * report["var_standard_error"]


@pytest.mark.slow
@pytest.mark.parametrize("sampler, steps, evaluate_at", [("ddpm", None, "x_t"), ("ddim", 1000, "x_t")])
def test_ideal_guidance_reproduces_the_posterior(sampler, steps, evaluate_at):
    """Mean and variance (the mean alone, for every combination: test_guidance_exact.py)."""
    report = toy("ideal", sampler=sampler, steps=steps, eta=1.0 if sampler == "ddim" else 0.0,
                 evaluate_at=evaluate_at, timesteps=2000)
    assert within(report), report
    assert abs(report["target_mean"] - 0.5) > 0.2  # the guidance really had to move it


@pytest.mark.slow
def test_baselines_miss_the_posterior():
    """A check that the toy can tell modes apart: the baselines land clearly off target."""
    for mode in ("mismatched", "forward", "reverse-approx"):
        report = toy(mode, lam=10.0)
        assert not within(report, sigmas=5.0), (mode, report)


def test_reverse_gradient_vanishes_at_T_while_baselines_do_not():
    denoiser = gaussian_denoiser([0.5], [0.3])
    x_T = torch.randn(256, 1, generator=torch.Generator().manual_seed(0))
    y = torch.full_like(x_T, -0.5)
    lam = torch.full((256,), 2.0)
    T = denoiser.schedule.timesteps - 1
    norms = {m: float(get_guidance(m).gradient(x_T, T, denoiser, y, lam).abs().mean())
             for m in ("reverse", "reverse-approx", "mismatched", "forward", "ideal")}
    assert norms["reverse"] < 0.05 * norms["mismatched"]
    assert norms["reverse"] < 0.05 * norms["forward"]
    assert norms["ideal"] < 0.05 * norms["mismatched"]
    assert norms["mismatched"] > 1.0


def test_reverse_gradient_is_the_jacobian_product():
    """reverse = J^T (-2 lam (mu0 - y)) on a real network; reverse-approx drops J."""
    denoiser = gaussian_denoiser([0.2, -0.1], [0.5, 0.7])
    x = torch.randn(4, 2, generator=torch.Generator().manual_seed(1))
    y, lam, i = torch.zeros(4, 2), torch.full((4,), 3.0), 400
    g = get_guidance("reverse").gradient(x, i, denoiser, y, lam)
    mu0, _, k = denoiser.network.posterior(x, i)
    torch.testing.assert_close(g, -2 * 3.0 * k * (mu0 - y), atol=1e-5, rtol=1e-4)
    approx = get_guidance("reverse-approx").gradient(x, i, denoiser, y, lam)
    torch.testing.assert_close(approx, -2 * 3.0 * (mu0 - y), atol=1e-5, rtol=1e-4)


def test_ideal_mode_needs_the_analytic_model(tiny_model_dir):
    denoiser = load_model(tiny_model_dir)
    x = torch.zeros(1, 3, 16, 20)
    with pytest.raises(AnomsynthError, match="analytic Gaussian"):
        list(guided_steps(denoiser, x, SamplerConfig(guidance="ideal", lam=1.0, steps=2), [0]))


# --- on a real (tiny) UNet ----------------------------------------------------------------------

@pytest.mark.parametrize("mode", [m for m in GUIDANCE_MODES if m != "ideal"])
@pytest.mark.parametrize(
    "sampler, steps, evaluate_at", [("ddim", 5, "x_t"), ("ddpm", 5, "x_t"), ("ddpm", None, "mean")]
)
def test_every_mode_runs_and_records_steps(tiny_model_dir, mode, sampler, steps, evaluate_at):
    """Shapes and bookkeeping on a real network (the values are checked on the analytic model)."""
    denoiser = load_model(tiny_model_dir)
    x_in = torch.rand(2, 3, 16, 20) * 2 - 1
    t_start = 600 if steps else 5  # DDPM at the mean runs every timestep: 5 of them
    config = SamplerConfig(guidance=mode, lam=lam_from_strength(1e4, 3 * 16 * 20), sampler=sampler, steps=steps,
                           t_start=t_start, evaluate_at=evaluate_at)
    records = list(guided_steps(denoiser, x_in, config, [0, 1]))
    assert len(records) == 5 and records[0].t == t_start and records[-1].next_index == -1
    for r in records:
        assert r.x_t.shape == r.x0_hat.shape == r.grad.shape == (2, 3, 16, 20)
        assert r.grad_norm.shape == (2,)
    if mode == "none":
        assert all(float(r.grad_norm.max()) == 0 for r in records)
    else:
        assert float(records[1].grad_norm.min()) > 0


def test_guidance_pulls_toward_the_input(tiny_model_dir):
    denoiser = load_model(tiny_model_dir)
    x_in = torch.rand(1, 3, 16, 20) * 2 - 1
    def distance(strength):
        config = SamplerConfig(guidance="mismatched", lam=lam_from_strength(strength, 960), steps=20)
        out = run_sampler(denoiser, x_in, config, [0]).images
        return float((out - x_in).pow(2).mean())
    assert distance(3e3) < 0.5 * distance(0.0)


def test_same_seed_same_bits_and_batch_independence(tiny_model_dir):
    """The same seeds give the same bits; a row of a batch of the same shape keeps its bits when
    another row's seed changes; a row alone (another batch shape, other kernels) agrees to 1e-4."""
    denoiser = load_model(tiny_model_dir)
    x_in = torch.rand(3, 3, 16, 20) * 2 - 1
    config = SamplerConfig(guidance="reverse", lam=2.0, steps=4, sampler="ddpm", t_start=300)
    a = run_sampler(denoiser, x_in, config, [5, 6, 7]).images
    b = run_sampler(denoiser, x_in, config, [5, 6, 7]).images
    assert torch.equal(a, b)
    c = run_sampler(denoiser, x_in, config, [5, 9, 7]).images
    assert torch.equal(a[0], c[0])
    assert not torch.allclose(a[1], c[1], atol=1e-3)
    alone = run_sampler(denoiser, x_in[2:], config, [7]).images
    torch.testing.assert_close(alone[0], a[2], atol=1e-4, rtol=0)


def test_callback_stops_between_steps(tiny_model_dir):
    denoiser = load_model(tiny_model_dir)
    seen = []
    result = run_sampler(denoiser, torch.zeros(1, 3, 16, 20), SamplerConfig(guidance="none", steps=10), [0],
                         callback=lambda r: seen.append(r.step) or r.step == 2)
    assert seen == [0, 1, 2] and result.stopped and result.steps_done == 3


def test_exploding_guidance_names_the_step_and_the_fix(tiny_model_dir):
    denoiser = load_model(tiny_model_dir)
    config = SamplerConfig(guidance="mismatched", lam=1e38, steps=10, sampler="ddim")
    with pytest.raises(AnomsynthError, match=r"NaN/inf at step \d+ of 10 .*lower the strength"):
        run_sampler(denoiser, torch.rand(1, 3, 16, 20), config, [0])


@pytest.mark.parametrize("bad, message", [
    (dict(sampler="euler"), "unknown sampler"), (dict(guidance="magic"), "unknown guidance"),
    (dict(t_start=0), r"t_start must be at least 1 \(or None\), got 0"), (dict(steps=0), "steps must be"),
    (dict(eta=2.0), "eta must be"), (dict(lam=float("nan")), "finite"), (dict(evaluate_at="x0"), "evaluate_at"),
    (dict(robust_scale=0.0), r"robust_scale must be in \(0, 10\]"), (dict(robust_scale=-1.0), "robust_scale must be"),
    (dict(evaluate_at="mean", sampler="ddim"), r"evaluate_at='mean' with ddim misses the target.*valid: "),
    (dict(evaluate_at="mean", sampler="ddpm", steps=50), r"with respaced ddpm .*valid: .*'mean' with ddpm over every"),
])
def test_bad_settings(tiny_model_dir, bad, message):
    denoiser = load_model(tiny_model_dir)
    with pytest.raises(AnomsynthError, match=message):
        list(guided_steps(denoiser, torch.zeros(1, 3, 16, 20), SamplerConfig(**bad), [0]))


# --- the robust similarity ------------------------------------------------------------------------

def test_robust_gradient_is_the_gradient_of_its_penalty():
    """The closed-form weight of mismatched / forward equals autograd of the Geman-McClure penalty,
    and each pixel's penalty sums to c^2 r^2 / (r^2 + c^2) over its channels."""
    a = torch.randn(2, 3, 4, 5, generator=torch.Generator().manual_seed(0), requires_grad=True)
    b, lam, c = torch.randn(2, 3, 4, 5, generator=torch.Generator().manual_seed(1)), torch.tensor([2.0, 0.5]), 0.4
    log_r = -(lam.view(2, 1, 1, 1) * penalty(a - b, c)).sum()
    (auto,) = torch.autograd.grad(log_r, a)
    torch.testing.assert_close(l2_gradient(a.detach(), b, lam, c), auto, atol=1e-6, rtol=1e-5)
    r2 = ((a.detach() - b) ** 2).sum(1)
    torch.testing.assert_close(penalty(a.detach() - b, c).sum(1), c**2 * r2 / (r2 + c**2), atol=1e-6, rtol=1e-5)


def test_robust_similarity_holds_small_differences_and_lets_large_ones_go():
    lam = torch.tensor([1.0])
    near = torch.full((1, 3, 2, 2), 0.01)
    far = torch.full((1, 3, 2, 2), 2.0)
    zero = torch.zeros(1, 3, 2, 2)
    torch.testing.assert_close(l2_gradient(near, zero, lam, 0.5), l2_gradient(near, zero, lam), rtol=5e-3, atol=1e-6)
    assert float(l2_gradient(far, zero, lam, 0.5).abs().max()) < 0.001 * float(l2_gradient(far, zero, lam).abs().max())


def test_robust_reverse_guidance_on_a_real_network(tiny_model_dir):
    """A huge scale is the squared difference; a small one weakens the pull where mu0 is far from y."""
    denoiser = load_model(tiny_model_dir)
    x = torch.randn(2, 3, 16, 20, generator=torch.Generator().manual_seed(2))
    y, lam, i = torch.rand(2, 3, 16, 20) * 2 - 1, torch.full((2,), 1.0), 500
    reverse = get_guidance("reverse").gradient
    plain = reverse(x, i, denoiser, y, lam)
    torch.testing.assert_close(reverse(x, i, denoiser, y, lam, robust_scale=1e3), plain,
                               atol=1e-3 * float(plain.abs().mean()), rtol=1e-3)
    robust = reverse(x, i, denoiser, y, lam, robust_scale=0.3)
    assert float(robust.abs().mean()) < 0.5 * float(plain.abs().mean())
    with pytest.raises(AnomsynthError, match="closed form only for the squared difference"):
        get_guidance("ideal").gradient(x, i, denoiser, y, lam, robust_scale=0.3)


def test_robust_scale_flows_from_the_edit_settings(tiny_model_dir):
    from anomsynth.diffusion.edit import edit_images
    from anomsynth.diffusion.edit_config import EditConfig

    denoiser = load_model(tiny_model_dir)
    image = torch.rand(3, 16, 20, generator=torch.Generator().manual_seed(3))
    config = EditConfig(strength=3e4, steps=3, t_start=800)
    assert config.sampler_config(960).robust_scale is None
    assert EditConfig(robust_scale=0.2).sampler_config(960).robust_scale == 0.2
    assert EditConfig.from_dict({"robust_scale": "0.2"}).robust_scale == 0.2
    assert EditConfig(robust_scale=0.2).cli_args()[-2:] == ["--robust-scale", "0.2"]
    plain = edit_images(denoiser, [image], config, [0]).edited_model[0]
    robust = edit_images(denoiser, [image], replace(config, robust_scale=0.05), [0]).edited_model[0]
    assert float((robust - plain).abs().mean()) > 1e-3  # the scale reaches the sampler's guidance
    again = edit_images(denoiser, [image], replace(config, robust_scale=0.05), [0]).edited_model[0]
    torch.testing.assert_close(again, robust, atol=1e-5, rtol=0)
