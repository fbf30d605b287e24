"""The analytic Gaussian model: data x0 ~ N(m, s^2 I), where everything is closed-form.

For x_t = sqrt(a) x0 + sqrt(1 - a) eps (a = alpha_bar_t), per dimension:

* q(x0 | x_t) = N(mu0, v) with  k = sqrt(a) s^2 / (a s^2 + 1 - a),
  mu0 = m + k (x_t - sqrt(a) m),  v = s^2 (1 - a) / (a s^2 + 1 - a);
  the optimal epsilon-predictor is eps = (x_t - sqrt(a) mu0) / sqrt(1 - a).
* The ideal guidance of the paper's Eq. (3) with r(x0, y) = exp(-lam (x0 - y)^2):
  log E[r | x_t] = const - lam (mu0 - y)^2 / (1 + 2 lam v), so
  g* = -2 lam k (mu0 - y) / (1 + 2 lam v).
* The guided target q(x0 | y) ∝ N(m, s^2) exp(-lam (x0 - y)^2) is N(mu, sigma^2) with
  1 / sigma^2 = 1 / s^2 + 2 lam and mu = sigma^2 (m / s^2 + 2 lam y).

Samples are (N, D) tensors; mean, std, input and lam broadcast over D.
"""

from __future__ import annotations

import torch
from torch import nn

from anomsynth.diffusion.denoiser import Denoiser
from anomsynth.diffusion.noise_schedule import NoiseSchedule, broadcast


class GaussianOptimalDenoiser(nn.Module):
    """The exact epsilon-predictor of N(mean, std^2 I) data under ``schedule``; (x (N, D), i) -> eps."""

    def __init__(self, mean: torch.Tensor, std: torch.Tensor, schedule: NoiseSchedule):
        super().__init__()
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32).flatten())
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32).flatten())
        self.register_buffer("alpha_bar", schedule.alpha_bar.float())
        self.schedule_config = schedule.to_config()

    @classmethod
    def from_spec(cls, spec: dict) -> GaussianOptimalDenoiser:
        return cls(torch.tensor(spec["mean"]), torch.tensor(spec["std"]), NoiseSchedule.from_config(spec["schedule"]))

    def posterior(self, x: torch.Tensor, index) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(mu0, v, k) of q(x0 | x_t) for x (N, D) at code index/indices ``index``."""
        a = broadcast(self.alpha_bar[torch.as_tensor(index, device=x.device)], x)
        var = self.std**2
        k = a.sqrt() * var / (a * var + 1 - a)
        mu0 = self.mean + k * (x - a.sqrt() * self.mean)
        v = var * (1 - a) / (a * var + 1 - a)
        return mu0, v, k

    def forward(self, x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        a = broadcast(self.alpha_bar[index], x)
        mu0, _, _ = self.posterior(x, index)
        return (x - a.sqrt() * mu0) / (1 - a).sqrt()

    def ideal_guidance(self, x: torch.Tensor, index: int, y: torch.Tensor, lam: torch.Tensor) -> torch.Tensor:
        """g*(x) = grad_x log E_{q(x0 | x)}[exp(-lam ||x0 - y||^2)] (index -1: x is x0)."""
        lam = broadcast(lam, x)
        if index < 0:
            return -2.0 * lam * (x - y)
        mu0, v, k = self.posterior(x, index)
        return -2.0 * lam * k * (mu0 - y) / (1 + 2 * lam * v)


def gaussian_denoiser(mean, std, schedule: NoiseSchedule | None = None) -> Denoiser:
    """A Denoiser for N(mean, std^2) data (epsilon prediction, no clipping)."""
    schedule = schedule or NoiseSchedule.named("linear", 1000)
    network = GaussianOptimalDenoiser(torch.as_tensor(mean), torch.as_tensor(std), schedule)
    spec = {
        "type": "analytic.GaussianOptimalDenoiser",
        "mean": network.mean.tolist(),
        "std": network.std.tolist(),
        "schedule": schedule.to_config(),
    }
    return Denoiser(network, schedule, "epsilon", None, clip_x0=False, spec=spec, description="analytic Gaussian")


def guided_target(mean, std, y, lam) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and variance (D,) of q(x0 | y) ∝ N(mean, std^2) exp(-lam (x0 - y)^2)."""
    mean, std, y = (torch.as_tensor(v, dtype=torch.float64).flatten() for v in (mean, std, y))
    precision = 1.0 / std**2 + 2.0 * lam
    variance = 1.0 / precision
    return variance * (mean / std**2 + 2.0 * lam * y), variance.expand_as(mean + y)
