"""The analytic Gaussian experiment: sample with a guidance mode, compare with the true target.

Used by ``python -m anomsynth toy``, the table in docs/engine.md, the tests and the app's teaching tab.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from anomsynth.diffusion.analytic import gaussian_denoiser, guided_target
from anomsynth.diffusion.edit_config import EditConfig, SamplerConfig
from anomsynth.diffusion.noise_schedule import NoiseSchedule
from anomsynth.diffusion.sampler import run_sampler
from anomsynth.errors import AnomsynthError

# the settings the toy shares with an edit; their defaults and CLI options are EditConfig's
SHARED_SETTINGS = ("guidance", "sampler", "steps", "eta", "evaluate_at", "seed")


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
