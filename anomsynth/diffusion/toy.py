"""The analytic Gaussian experiment: sample with a guidance mode, compare with the true target.

Used by ``python -m anomsynth toy``, the table in docs/engine.md, the tests and the app's teaching tab.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from anomsynth.diffusion.analytic import gaussian_denoiser, guided_target
from anomsynth.diffusion.edit_config import EditConfig, SamplerConfig
from anomsynth.diffusion.noise_schedule import NoiseSchedule
from anomsynth.diffusion.sampler import run_sampler
from anomsynth.errors import AnomsynthError

# the settings the toy shares with an edit; their defaults and CLI options are EditConfig's
SHARED_SETTINGS = ("guidance", "sampler", "steps", "eta", "evaluate_at", "seed")
G_BOUND = 1e6  # mean |g| past this (or non-finite): the run diverged (a converging run stays below ~1e3 here)


def first_divergence(t, grad, samples) -> tuple[int, int] | None:
    """``(step, t)`` (step 1-based) at which a run diverged: its mean |g| per step ``grad`` (S,)
    non-finite or past :data:`G_BOUND`, or (no such step) its final ``samples`` non-finite or
    past it; None if it did not. ``t`` (S,) is each step's noise level."""
    grad = np.asarray(grad, dtype=np.float64)
    bad = ~np.isfinite(grad) | (np.abs(grad) > G_BOUND)
    if bad.any():
        k = int(np.argmax(bad))
        return k + 1, int(t[k])
    samples = np.asarray(samples, dtype=np.float64)
    if not np.isfinite(samples).all() or np.abs(samples).max(initial=0) > G_BOUND:
        return len(grad), int(t[-1]) if len(grad) else 0
    return None


@dataclass(frozen=True)
class ToyExperiment:
    """Prior N(prior_mean, prior_std^2) per dimension, input y, r = exp(-lam (x - y)^2); the
    sampler settings (and their defaults) are :class:`EditConfig`'s, with lam for strength."""

    prior_mean: list[float]
    prior_std: list[float]
    input: list[float]
    lam: float
    guidance: str = EditConfig.guidance
    samples: int = 4000
    seed: int = EditConfig.seed
    sampler: str = EditConfig.sampler
    steps: int | None = EditConfig.steps  # None: DDIM 50, DDPM every timestep
    eta: float = EditConfig.eta
    evaluate_at: str = EditConfig.evaluate_at
    schedule: str = "linear"
    timesteps: int = 1000


def _broadcast_lists(*lists: list[float]) -> list[list[float]]:
    dims = max(len(v) for v in lists)
    out = []
    for values in lists:
        if len(values) not in (1, dims):
            raise AnomsynthError(f"per-dimension lists must have 1 or {dims} values, got {len(values)}")
        out.append(values * dims if len(values) == 1 else values)
    return out


def run_toy(experiment: ToyExperiment, return_samples: bool = False, on_step=None) -> dict:
    """Sample ``experiment.samples`` points; return sample and target moments per dimension.
    ``on_step(record)`` sees every reverse step (the teaching tab traces |g| with it)."""
    mean, std, y = _broadcast_lists(experiment.prior_mean, experiment.prior_std, experiment.input)
    if min(std) <= 0:
        raise AnomsynthError("--prior-std must be positive")
    if experiment.samples < 2:
        raise AnomsynthError("--samples must be at least 2")
    schedule = NoiseSchedule.named(experiment.schedule, experiment.timesteps)
    denoiser = gaussian_denoiser(mean, std, schedule)
    x_input = torch.tensor(y, dtype=torch.float32).expand(experiment.samples, len(y)).contiguous()
    config = SamplerConfig(
        guidance=experiment.guidance, lam=experiment.lam, sampler=experiment.sampler, steps=experiment.steps,
        eta=experiment.eta, evaluate_at=experiment.evaluate_at,
    )
    first_grad = {}

    def remember_first(record):
        if record.step == 0:
            first_grad["norm"] = float(record.grad.abs().mean())
        if on_step is not None:
            on_step(record)

    with torch.no_grad():
        result = run_sampler(denoiser, x_input, config, experiment.seed, callback=remember_first)
    samples = result.images.double()
    target_mean, target_var = guided_target(mean, std, y, experiment.lam)
    n = experiment.samples
    sample_var = samples.var(dim=0)
    report = {
        "guidance": experiment.guidance,
        "sampler": experiment.sampler,
        "steps": result.steps_done,
        "evaluate_at": experiment.evaluate_at,
        "lam": experiment.lam,
        "samples": n,
        "sample_mean": samples.mean(dim=0).tolist(),
        "sample_var": sample_var.tolist(),
        "target_mean": target_mean.tolist(),
        "target_var": target_var.tolist(),
        "prior_mean": mean,
        "prior_var": [s**2 for s in std],
        "mean_standard_error": (sample_var / n).sqrt().tolist(),
        "var_standard_error": (sample_var * (2.0 / (n - 1)) ** 0.5).tolist(),
        "mean_abs_guidance_at_T": first_grad.get("norm", 0.0),
    }
    if len(mean) == 1:
        for key in ("sample_mean", "sample_var", "target_mean", "target_var", "prior_mean", "prior_var",
                    "mean_standard_error", "var_standard_error"):
            report[key] = report[key][0]
    if return_samples:
        report["samples_tensor"] = samples
    return report


def exact_moments(prior_mean: float, prior_std: float, y: float, lam: float, guidance: str = "ideal",
                  sampler: str = "ddim", steps: int | None = None, eta: float = 0.0, evaluate_at: str = "x_t",
                  schedule: str = "linear", timesteps: int = 1000) -> tuple[float, float]:
    """The exact (mean, variance) of the 1-D toy's final sample, without sampling.

    For Gaussian data every mode's step is affine in x plus Gaussian noise, x_j = P x_i + Q + s z,
    so the moments propagate as m' = P m + Q, v' = P^2 v + s^2 from x_T ~ N(0, 1). P and Q come
    from the library's own step (the sampler's update run on x = 0 and x = 1 with zero noise),
    so this is the sampler's answer at ``steps`` with the sampling noise removed.
    """
    from anomsynth.diffusion.guidance import Guidance, get_guidance
    from anomsynth.diffusion.reverse_steps import make_step
    from anomsynth.diffusion.sampler import GUIDED_UPDATES, guide_at_x_t, timestep_indices

    schedule_ = NoiseSchedule.named(schedule, timesteps)
    denoiser = gaussian_denoiser([prior_mean], [prior_std], schedule_)
    config = SamplerConfig(guidance=guidance, lam=lam, sampler=sampler, steps=steps, eta=eta, evaluate_at=evaluate_at)
    config.validate(timesteps)
    scheduler = make_step(sampler, schedule_, False, eta)
    points = torch.tensor([[0.0], [1.0]], dtype=torch.float64)
    guide = Guidance(get_guidance(guidance), denoiser, torch.full_like(points, float(y)),
                     torch.full((2,), float(lam), dtype=torch.float64))
    update = GUIDED_UPDATES[evaluate_at] if guide.active else guide_at_x_t
    indices = timestep_indices(timesteps - 1, config.resolved_steps)
    mean, var = 0.0, 1.0
    for n, i in enumerate(indices):
        j = indices[n + 1] if n + 1 < len(indices) else -1
        std = scheduler.noise_std(i, j)
        _, _, moved, _ = update(scheduler, guide, denoiser, points, i, j, torch.zeros_like(points) if std > 0 else None)
        q, p = float(moved[0, 0]), float(moved[1, 0] - moved[0, 0])
        noise_var = scheduler.variance(i, j) if update is not guide_at_x_t and std > 0 else std**2
        mean, var = p * mean + q, p * p * var + noise_var
    return mean, var


def scalar_moments(alpha_bar: list[float], prior_mean: float, prior_std: float, y: float, lam: float,
                   sampler: str = "ddim", steps: int | None = None, rule: str = "x_t") -> tuple[float, float]:
    """The same exact (mean, variance) as :func:`exact_moments` for ``ideal`` guidance (``lam`` 0:
    unguided), in plain floats (microseconds a step, for the teaching tab's curves): the DDPM /
    DDIM (eta 0) step rules restated for 1-D Gaussian data. ``rule``: 'x_t' (score correction),
    'mean' (the authors': mu + Sigma g_j(mu)) or 'mean-at-i' (a former, refused DDIM rule:
    g_j(mu) as a correction at level i). Tested against :func:`exact_moments`."""
    from anomsynth.diffusion.sampler import timestep_indices

    m0, s2 = float(prior_mean), float(prior_std) ** 2

    def posterior(a: float) -> tuple[float, float, float]:  # mu0(x) = k x + b, Var[x0 | x]
        k = math.sqrt(a) * s2 / (a * s2 + 1 - a)
        return k, m0 - k * math.sqrt(a) * m0, s2 * (1 - a) / (a * s2 + 1 - a)

    def ideal(a: float) -> tuple[float, float]:  # g*(x) = slope x + intercept
        k, b, v = posterior(a)
        c = -2 * lam * k / (1 + 2 * lam * v)
        return c * k, c * (b - y)

    a_of = lambda n: 1.0 if n < 0 else float(alpha_bar[n])  # noqa: E731
    indices = timestep_indices(len(alpha_bar) - 1, steps)
    mean, var = 0.0, 1.0
    for n, i in enumerate(indices):
        j = indices[n + 1] if n + 1 < len(indices) else -1
        a_i, a_j = a_of(i), a_of(j)
        k, b, _ = posterior(a_i)
        if sampler == "ddpm":
            beta = 1 - a_i / a_j
            c_x0, c_xt = math.sqrt(a_j) * beta / (1 - a_i), math.sqrt(1 - beta) * (1 - a_j) / (1 - a_i)
            noise = beta * (1 - a_j) / (1 - a_i) if j >= 0 else 0.0
            p, q = c_x0 * k + c_xt, c_x0 * b  # the posterior mean, p x + q
            shift = math.sqrt(a_j / a_i) * beta  # the score correction's weight on g
        else:  # DDIM, eta = 0
            d = math.sqrt(1 - a_j)
            p = math.sqrt(a_j) * k + d * (1 - math.sqrt(a_i) * k) / math.sqrt(1 - a_i)
            q = math.sqrt(a_j) * b - d * math.sqrt(a_i) * b / math.sqrt(1 - a_i)
            noise, shift = 0.0, math.sqrt(a_j) * (1 - a_i) / math.sqrt(a_i) - d * math.sqrt(1 - a_i)
        if rule == "x_t":
            gs, gi = ideal(a_i)
            p, q = p + shift * gs, q + shift * gi
        else:  # g at the deterministic update (level j), weighted by Sigma (DDPM) or c (DDIM, at level i)
            gs, gi = ideal(a_j)
            weight = noise if sampler == "ddpm" else shift
            p, q = p + weight * gs * p, q + weight * (gs * q + gi)
        mean, var = p * mean + q, p * p * var + noise
    return mean, var
