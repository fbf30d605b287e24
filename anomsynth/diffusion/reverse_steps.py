"""One reverse step of DDPM and of DDIM, as small pure-math objects (diffusers' ``step()`` shape).

A step goes from code index i to a smaller index j (j = -1: the clean image); a_i, a_j are
alpha_bar at both ends (a_j = 1 at the end). With respacing (j < i - 1) the step uses the
respaced beta 1 - a_i / a_j, as diffusers' schedulers do after ``set_timesteps``.

Guidance g = grad log r at x_i enters as a **score correction at level i** (Dhariwal & Nichol
2021, Sec. 4.2): eps' = eps - sqrt(1 - a_i) g, i.e. x0' = x0 + (1 - a_i) / sqrt(a_i) g, and
the ordinary step runs with the corrected prediction (x0' clipped when the model clips). For
Gaussian data and the ideal g this is the exact denoiser of the guided distribution, so the
mean of x_j is right for any step count (tests/test_guidance_exact.py). Without clipping the
correction adds ``shift_scale(i, j) * g`` to the unguided x_j.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from anomsynth.diffusion.denoiser import Prediction
from anomsynth.diffusion.noise_schedule import NoiseSchedule, alpha_bar_at, eps_from_x0
from anomsynth.errors import AnomsynthError


@dataclass(frozen=True)
class ReverseStep:
    """What DDPM and DDIM share: the schedule, clipping, and the guided clean estimate."""

    schedule: NoiseSchedule
    clip_x0: bool = False

    def alpha_bars(self, i: int, j: int) -> tuple[float, float]:
        return float(alpha_bar_at(self.schedule, i)), float(alpha_bar_at(self.schedule, j))

    def clip(self, x0: torch.Tensor) -> torch.Tensor:
        return x0.clamp(-1.0, 1.0) if self.clip_x0 else x0

    def guided_x0(self, prediction: Prediction, i: int, g: torch.Tensor | None) -> torch.Tensor:
        """mu0 from the score-corrected eps' = eps - sqrt(1 - a_i) g, clipped as the model clips."""
        if g is None:
            return self.clip(prediction.x0)
        a_i = float(alpha_bar_at(self.schedule, i))
        return self.clip(prediction.x0 + ((1.0 - a_i) / math.sqrt(a_i)) * g)

    def step(self, x_t: torch.Tensor, prediction: Prediction, i: int, j: int,
             g: torch.Tensor | None = None, noise: torch.Tensor | None = None) -> torch.Tensor:
        """x_j (B, ...) from x_t = x_i, its prediction, the guidance g at (x_i, i) and noise z."""
        x_next = self.update(x_t, self.guided_x0(prediction, i, g), i, j)
        std = self.noise_std(i, j)
        if std > 0:
            if noise is None:
                raise AnomsynthError("this step is stochastic: pass the noise")
            x_next = x_next + std * noise
        return x_next

    def update(self, x_t: torch.Tensor, x0: torch.Tensor, i: int, j: int) -> torch.Tensor:
        raise NotImplementedError

    def noise_std(self, i: int, j: int) -> float:
        raise NotImplementedError

    def shift_scale(self, i: int, j: int) -> float:
        raise NotImplementedError


@dataclass(frozen=True)
class DDPMStep(ReverseStep):
    """Ancestral sampling (Ho et al.): x_j ~ N(posterior mean from (x0, x_i), Sigma)."""

    def coefficients(self, i: int, j: int) -> tuple[float, float, float]:
        """(coefficient of x0, coefficient of x_i, posterior variance Sigma) of q(x_j | x_i, x0)."""
        a_i, a_j = self.alpha_bars(i, j)
        beta = 1.0 - a_i / a_j
        return (math.sqrt(a_j) * beta / (1.0 - a_i), math.sqrt(1.0 - beta) * (1.0 - a_j) / (1.0 - a_i),
                beta * (1.0 - a_j) / (1.0 - a_i))

    def update(self, x_t, x0, i, j):
        """The posterior mean sqrt(a_j) beta / (1 - a_i) x0 + sqrt(1 - beta) (1 - a_j) / (1 - a_i) x_i."""
        c_x0, c_xt, _ = self.coefficients(i, j)
        return c_x0 * x0 + c_xt * x_t

    def variance(self, i: int, j: int) -> float:
        return self.coefficients(i, j)[2]

    def noise_std(self, i, j):
        return math.sqrt(self.variance(i, j)) if j >= 0 else 0.0

    def shift_scale(self, i, j):
        """sqrt(a_j / a_i) (1 - a_i / a_j): the score correction's weight on g (about beta for one step)."""
        a_i, a_j = self.alpha_bars(i, j)
        return math.sqrt(a_j / a_i) * (1.0 - a_i / a_j)


@dataclass(frozen=True)
class DDIMStep(ReverseStep):
    """DDIM (Song et al.): x_j = sqrt(a_j) x0 + sqrt(1 - a_j - sigma^2) eps + sigma z, with
    sigma = eta sqrt((1 - a_j) / (1 - a_i) (1 - a_i / a_j)); eps is re-derived from the clipped x0."""

    eta: float = 0.0

    def noise_std(self, i, j):
        if j < 0 or self.eta == 0:
            return 0.0
        a_i, a_j = self.alpha_bars(i, j)
        return self.eta * math.sqrt((1.0 - a_j) / (1.0 - a_i) * (1.0 - a_i / a_j))

    def direction(self, i: int, j: int) -> float:
        """sqrt(1 - a_j - sigma^2), the weight of eps."""
        _, a_j = self.alpha_bars(i, j)
        return math.sqrt(max(1.0 - a_j - self.noise_std(i, j) ** 2, 0.0))

    def update(self, x_t, x0, i, j):
        a_i, a_j = self.alpha_bars(i, j)
        return math.sqrt(a_j) * x0 + self.direction(i, j) * eps_from_x0(x_t, x0, a_i)

    def shift_scale(self, i, j):
        """sqrt(a_j) (1 - a_i) / sqrt(a_i) - sqrt(1 - a_j - sigma^2) sqrt(1 - a_i); grows like
        1 / sqrt(a_i) at high noise, which the clipping of x0' keeps in bounds."""
        a_i, a_j = self.alpha_bars(i, j)
        return math.sqrt(a_j) * (1.0 - a_i) / math.sqrt(a_i) - self.direction(i, j) * math.sqrt(1.0 - a_i)


def make_step(sampler: str, schedule: NoiseSchedule, clip_x0: bool = False, eta: float = 0.0) -> ReverseStep:
    """The step object of a sampler name (``ddpm`` or ``ddim``; eta is DDIM's)."""
    if sampler == "ddpm":
        return DDPMStep(schedule, clip_x0)
    if sampler == "ddim":
        return DDIMStep(schedule, clip_x0, eta)
    raise AnomsynthError(f"unknown sampler {sampler!r}; choose one of ddim, ddpm")
