"""Noise schedules and the conversions between epsilon, v and x0 predictions.

All functions are pure. ``alpha_bar`` is indexed by the code index i = t - 1 (see the package
docstring); :func:`alpha_bar_at` maps the index -1 (t = 0) to 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from anomsynth.errors import AnomsynthError

SCHEDULES = ("linear", "cosine", "sigmoid")


def linear_betas(timesteps: int, beta_start: float | None = None, beta_end: float | None = None) -> torch.Tensor:
    """DDPM's linear schedule; defaults 1e-4..2e-2 scaled by 1000 / T (denoising-diffusion-pytorch)."""
    scale = 1000.0 / timesteps
    start = scale * 1e-4 if beta_start is None else beta_start
    end = scale * 0.02 if beta_end is None else beta_end
    return torch.linspace(start, end, timesteps, dtype=torch.float64)


def _betas_from_alpha_bar(alpha_bar: torch.Tensor) -> torch.Tensor:
    """(T + 1,) alpha_bar on t = 0..T, normalised to 1 at t = 0 -> (T,) betas clipped to 0.999."""
    alpha_bar = alpha_bar / alpha_bar[0]
    return (1.0 - alpha_bar[1:] / alpha_bar[:-1]).clip(0.0, 0.999)


def cosine_betas(timesteps: int, s: float = 0.008) -> torch.Tensor:
    """Nichol & Dhariwal's cosine schedule: alpha_bar(u) = cos^2((u + s) / (1 + s) * pi / 2)."""
    u = torch.linspace(0, timesteps, timesteps + 1, dtype=torch.float64) / timesteps
    return _betas_from_alpha_bar(torch.cos((u + s) / (1 + s) * math.pi / 2) ** 2)


def sigmoid_betas(timesteps: int, start: float = -3.0, end: float = 3.0, tau: float = 1.0) -> torch.Tensor:
    """The sigmoid schedule of Jabri et al. (2212.11972) as denoising-diffusion-pytorch defines it.

    alpha_bar(u) = (sigmoid(end / tau) - sigmoid(((end - start) u + start) / tau))
                   / (sigmoid(end / tau) - sigmoid(start / tau)), u = t / T, renormalised at u = 0.
    Like that library, the two end values are computed in float32 (then used in float64), so
    the betas agree with its checkpoints to the last bit.
    """
    u = torch.linspace(0, timesteps, timesteps + 1, dtype=torch.float64) / timesteps
    v_start = torch.sigmoid(torch.tensor(start / tau, dtype=torch.float32)).double()
    v_end = torch.sigmoid(torch.tensor(end / tau, dtype=torch.float32)).double()
    alpha_bar = (v_end - torch.sigmoid((u * (end - start) + start) / tau)) / (v_end - v_start)
    return _betas_from_alpha_bar(alpha_bar)


def make_betas(kind: str, timesteps: int, **kwargs) -> torch.Tensor:
    """Betas (T,) float64 of a named schedule: ``linear``, ``cosine`` or ``sigmoid``."""
    builders = {"linear": linear_betas, "cosine": cosine_betas, "sigmoid": sigmoid_betas}
    if kind not in builders:
        raise AnomsynthError(f"unknown noise schedule {kind!r}; choose one of {', '.join(SCHEDULES)}")
    if timesteps < 1:
        raise AnomsynthError(f"a schedule needs at least 1 timestep, got {timesteps}")
    return builders[kind](timesteps, **kwargs)


@dataclass(frozen=True)
class NoiseSchedule:
    """A discrete forward process: betas (T,), and alpha_bar (T,) indexed by i = t - 1."""

    betas: torch.Tensor
    name: str = "custom"

    def __post_init__(self):
        betas = torch.as_tensor(self.betas, dtype=torch.float64).flatten()
        if betas.numel() == 0 or not torch.isfinite(betas).all() or (betas <= 0).any() or (betas >= 1).any():
            raise AnomsynthError("betas must be a non-empty list of numbers strictly between 0 and 1")
        object.__setattr__(self, "betas", betas)
        object.__setattr__(self, "alpha_bar", torch.cumprod(1.0 - betas, dim=0))

    @classmethod
    def named(cls, kind: str, timesteps: int = 1000, **kwargs) -> NoiseSchedule:
        return cls(make_betas(kind, timesteps, **kwargs), name=kind)

    @property
    def timesteps(self) -> int:
        return int(self.betas.numel())

    def to_config(self) -> dict:
        if self.name in SCHEDULES:
            return {"kind": self.name, "timesteps": self.timesteps}
        return {"kind": "betas", "betas": self.betas.tolist()}

    @classmethod
    def from_config(cls, config: dict) -> NoiseSchedule:
        kind = config.get("kind", "linear")
        if kind == "betas":
            return cls(torch.tensor(config["betas"], dtype=torch.float64))
        return cls.named(kind, int(config.get("timesteps", 1000)))


def alpha_bar_at(schedule: NoiseSchedule, index: torch.Tensor | int) -> torch.Tensor:
    """alpha_bar for code indices (any shape, float64); index -1 (t = 0) gives 1."""
    index = torch.as_tensor(index, dtype=torch.long)
    padded = torch.cat([torch.ones(1, dtype=torch.float64), schedule.alpha_bar])
    return padded[index + 1]


def broadcast(values: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """(B,) or scalar values -> shape (B, 1, ..., 1) matching ``like``, in its dtype and device."""
    values = torch.as_tensor(values).to(device=like.device, dtype=like.dtype)
    if values.ndim == 0:
        values = values.expand(like.shape[0])
    return values.reshape(-1, *([1] * (like.ndim - 1)))


def x0_from_eps(x_t: torch.Tensor, eps: torch.Tensor, alpha_bar: torch.Tensor) -> torch.Tensor:
    """mu0 = (x_t - sqrt(1 - a) eps) / sqrt(a)."""
    a = broadcast(alpha_bar, x_t)
    return (x_t - (1 - a).sqrt() * eps) / a.sqrt()


def eps_from_x0(x_t: torch.Tensor, x0: torch.Tensor, alpha_bar: torch.Tensor) -> torch.Tensor:
    """eps = (x_t - sqrt(a) x0) / sqrt(1 - a)."""
    a = broadcast(alpha_bar, x_t)
    return (x_t - a.sqrt() * x0) / (1 - a).sqrt()


def x0_from_v(x_t: torch.Tensor, v: torch.Tensor, alpha_bar: torch.Tensor) -> torch.Tensor:
    """x0 = sqrt(a) x_t - sqrt(1 - a) v (v = sqrt(a) eps - sqrt(1 - a) x0, Salimans & Ho)."""
    a = broadcast(alpha_bar, x_t)
    return a.sqrt() * x_t - (1 - a).sqrt() * v


def v_from_eps_x0(eps: torch.Tensor, x0: torch.Tensor, alpha_bar: torch.Tensor) -> torch.Tensor:
    """v = sqrt(a) eps - sqrt(1 - a) x0: the v-prediction training target."""
    a = broadcast(alpha_bar, eps)
    return a.sqrt() * eps - (1 - a).sqrt() * x0


def q_sample(x0: torch.Tensor, eps: torch.Tensor, alpha_bar: torch.Tensor) -> torch.Tensor:
    """Forward diffusion in one jump: x_t = sqrt(a) x0 + sqrt(1 - a) eps."""
    a = broadcast(alpha_bar, x0)
    return a.sqrt() * x0 + (1 - a).sqrt() * eps
