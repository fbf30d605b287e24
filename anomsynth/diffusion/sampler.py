"""Guided reverse diffusion (DDPM ancestral and DDIM), one step at a time.

:func:`guided_steps` is a generator: it yields a :class:`StepRecord` after every reverse step,
so callers (progress bars, the app's live view, Rerun) observe the loop without touching it, and
stop it by not asking for the next step. :func:`run_sampler` drains it and returns the result.

One step goes from code index i (noise level t = i + 1) to j (the next index, -1 = clean):

* DDPM (ancestral; over a subsequence of timesteps the respaced betas 1 - a_i / a_j are used):
  x_j = mean(x_i) + Sigma * g + sqrt(Sigma) z, Sigma the posterior variance (Ho et al.).
* DDIM (eta in [0, 1]): the guidance enters as a score correction, eps' = eps - sqrt(1 - a_i) g
  (Dhariwal & Nichol, Sec. 4.2): mu0 and eps are re-derived from eps', mu0 is clipped as in the
  unguided step, and the DDIM update proceeds. Without clipping this adds c * g to x_j with
  c = sqrt(a_j) (1 - a_i) / sqrt(a_i) - sqrt(1 - a_j - sigma^2) sqrt(1 - a_i) (the record's
  ``shift_scale``); c grows like 1 / sqrt(a_i) at high noise, which the clipping keeps in bounds.

Where g is evaluated (``evaluate_at``):
* ``mean`` (the authors): at the step's deterministic update x' (noise level j), with index j;
  mu0-based modes run the denoiser once more there.
* ``x_t``: at x_i itself, reusing the step's own denoiser call (cheaper).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterator, Sequence

import numpy as np
import torch

from anomsynth.diffusion.guidance import GuidanceMode, evaluate_guidance, get_guidance
from anomsynth.diffusion.models import Denoiser, Prediction
from anomsynth.diffusion.schedule import alpha_bar_at, eps_from_x0, q_sample, x0_from_eps
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import from_model_range

SAMPLERS = ("ddim", "ddpm")
EVALUATION_POINTS = ("mean", "x_t")


@dataclass
class StepRecord:
    """What one reverse step saw and did; tensors are (B, C, H, W) in [-1, 1] unless noted."""

    step: int  # 0-based count of steps done before this one
    total_steps: int
    index: int  # code index i of x_t (paper t = index + 1)
    next_index: int  # j; -1 means the result is the clean image
    x_t: torch.Tensor
    x0_hat: torch.Tensor  # mu0(x_t), clipped when the model clips
    grad: torch.Tensor  # g = grad log r_sim at the evaluation point
    grad_norm: torch.Tensor  # (B,) L2 norm of g per sample
    shift_scale: float  # c: x_next = update + c * g
    x_next: torch.Tensor

    @property
    def t(self) -> int:
        return self.index + 1


@dataclass
class SamplerConfig:
    """Settings of one guided sampling run (lam in [-1, 1] units, see guidance.py)."""

    guidance: str = "reverse"
    lam: float = 0.0
    sampler: str = "ddim"
    steps: int | None = 50  # None: every timestep from t_start down (DDPM's default)
    t_start: int | None = None  # paper units 1..T; None: start from pure noise at T
    eta: float = 0.0  # DDIM only
    evaluate_at: str = "x_t"  # as good as "mean" on the world (README), and cheaper

    def validate(self, timesteps: int) -> None:
        get_guidance(self.guidance)
        if self.sampler not in SAMPLERS:
            raise AnomsynthError(f"unknown sampler {self.sampler!r}; choose one of {', '.join(SAMPLERS)}")
        if self.evaluate_at not in EVALUATION_POINTS:
            raise AnomsynthError(f"evaluate_at must be one of {', '.join(EVALUATION_POINTS)}, got {self.evaluate_at!r}")
        if self.t_start is not None and not 1 <= self.t_start <= timesteps:
            raise AnomsynthError(f"t_start must be between 1 and T = {timesteps}, got {self.t_start}")
        if self.steps is not None and self.steps < 1:
            raise AnomsynthError(f"steps must be at least 1, got {self.steps}")
        if not 0.0 <= self.eta <= 1.0:
            raise AnomsynthError(f"eta must be in [0, 1], got {self.eta}")
        if not np.isfinite(self.lam) or self.lam < 0:
            raise AnomsynthError(f"guidance strength must be a finite number >= 0, got lam = {self.lam}")


def timestep_indices(start_index: int, steps: int | None) -> list[int]:
    """Descending code indices from ``start_index`` to 0, ``steps`` of them evenly spaced
    (all of them when steps is None or too large)."""
    if steps is None or steps >= start_index + 1:
        return list(range(start_index, -1, -1))
    grid = np.round(np.linspace(start_index, 0, steps)).astype(int)
    return sorted(set(grid.tolist()), reverse=True)


def step_coefficients(sampler: str, a_i: float, a_j: float, eta: float) -> dict:
    """Scalars of one step i -> j from alpha_bar at both ends (a_j = 1 at the end).

    Returns coefficients of x0 and of x_i (DDPM) or of x0 and eps (DDIM), the noise std and the
    guidance shift scale c.
    """
    if sampler == "ddpm":
        beta = 1.0 - a_i / a_j
        variance = beta * (1.0 - a_j) / (1.0 - a_i)
        return {
            "x0": np.sqrt(a_j) * beta / (1.0 - a_i),
            "x_t": np.sqrt(1.0 - beta) * (1.0 - a_j) / (1.0 - a_i),
            "eps": 0.0,
            "sigma": np.sqrt(variance),
            "shift": variance,
        }
    sigma = eta * np.sqrt((1.0 - a_j) / (1.0 - a_i) * (1.0 - a_i / a_j))
    direction = np.sqrt(max(1.0 - a_j - sigma**2, 0.0))
    shift = np.sqrt(a_j) * (1.0 - a_i) / np.sqrt(a_i) - direction * np.sqrt(1.0 - a_i)
    return {"x0": np.sqrt(a_j), "x_t": 0.0, "eps": direction, "sigma": sigma, "shift": shift}


def clip_if(denoiser: Denoiser, x0: torch.Tensor) -> torch.Tensor:
    return x0.clamp(-1.0, 1.0) if denoiser.clip_x0 else x0


def apply_update(coef: dict, x_t: torch.Tensor, x0: torch.Tensor, a_i: float) -> torch.Tensor:
    """The deterministic part of a step from x_t and its (clipped) mu0: DDPM's posterior mean or
    DDIM's sqrt(a_j) x0 + sqrt(1 - a_j - sigma^2) eps, eps re-derived from the clipped x0."""
    if coef["eps"]:
        return coef["x0"] * x0 + coef["eps"] * eps_from_x0(x_t, x0, a_i)
    return coef["x0"] * x0 + coef["x_t"] * x_t


def _noise(shape: Sequence[int], generators: list[torch.Generator], like: torch.Tensor) -> torch.Tensor:
    """(B, ...) standard normal noise: sample k from generator k (so a sample does not depend on
    the batch it is in), or the whole batch from one generator when there is one."""
    if len(generators) == 1:
        return torch.randn(tuple(shape), generator=generators[0]).to(like)
    return torch.stack([torch.randn(tuple(shape[1:]), generator=g) for g in generators]).to(like)


def make_generators(seeds: int | Sequence[int], batch: int) -> list[torch.Generator]:
    """One CPU generator per seed (noise is drawn on the CPU, so results agree across devices)."""
    seeds = [seeds] if isinstance(seeds, int) else list(seeds)
    if len(seeds) not in (1, batch):
        raise AnomsynthError(f"need one seed, or one seed per image: {len(seeds)} seeds for {batch} images")
    return [torch.Generator().manual_seed(int(s)) for s in seeds]


def guided_steps(
    denoiser: Denoiser,
    x_input: torch.Tensor,
    config: SamplerConfig,
    seeds: int | Sequence[int],
) -> Iterator[StepRecord]:
    """Yield one StepRecord per reverse step of guided sampling.

    x_input: (B, C, H, W) in [-1, 1] (the image to stay close to; for unguided sampling its
    content is unused except with t_start). seeds: one per sample, or a single int for the batch.
    """
    schedule = denoiser.schedule
    config.validate(schedule.timesteps)
    mode: GuidanceMode = get_guidance(config.guidance)
    generators = make_generators(seeds, x_input.shape[0])
    lam = torch.full((x_input.shape[0],), float(config.lam), device=x_input.device, dtype=x_input.dtype)
    start = schedule.timesteps - 1 if config.t_start is None else config.t_start - 1
    noise = _noise(x_input.shape, generators, x_input)
    if config.t_start is None:
        x = noise
    else:
        x = q_sample(x_input, noise, alpha_bar_at(schedule, start))
    indices = timestep_indices(start, config.steps)
    guided = config.guidance != "none" and config.lam > 0
    for step, i in enumerate(indices):
        j = indices[step + 1] if step + 1 < len(indices) else -1
        a_i, a_j = float(alpha_bar_at(schedule, i)), float(alpha_bar_at(schedule, j))
        coef = step_coefficients(config.sampler, a_i, a_j, config.eta)
        keep_graph = guided and mode.needs_graph and config.evaluate_at == "x_t"
        with torch.set_grad_enabled(keep_graph):
            source = x.detach().requires_grad_(keep_graph)
            prediction = denoiser.predict(source, i)
        x0 = clip_if(denoiser, prediction.x0.detach())
        update = apply_update(coef, x, x0, a_i)
        if not guided:
            grad = torch.zeros_like(x)
        elif config.evaluate_at == "x_t":
            grad = evaluate_guidance(mode, denoiser, source, i, x_input, lam, prediction)
        else:
            point_prediction = None
            if mode.uses_prediction and not mode.needs_graph and j >= 0:
                with torch.no_grad():
                    point_prediction = denoiser.predict(update, j)
            grad = evaluate_guidance(mode, denoiser, update, j, x_input, lam, point_prediction)
        grad = grad.detach()
        if not guided:
            x_next = update
        elif config.sampler == "ddpm":
            x_next = update + coef["shift"] * grad
        else:  # DDIM: score correction eps' = eps - sqrt(1 - a_i) g, then mu0 clipped as usual
            eps_guided = prediction.eps.detach() - np.sqrt(1.0 - a_i) * grad
            x_next = apply_update(coef, x, clip_if(denoiser, x0_from_eps(x, eps_guided, a_i)), a_i)
        if j >= 0 and coef["sigma"] > 0:
            x_next = x_next + coef["sigma"] * _noise(x.shape, generators, x)
        if not (torch.isfinite(x_next).all() and torch.isfinite(grad).all()):
            raise AnomsynthError(
                f"guidance produced NaN/inf at step {step + 1} of {len(indices)} (t = {i + 1}); "
                f"lower the strength (lam = {config.lam:.3g})"
            )
        yield StepRecord(step, len(indices), i, j, x.detach(), x0, grad,
                         grad.flatten(1).norm(dim=1), float(coef["shift"]), x_next.detach())
        x = x_next.detach()


@dataclass
class SampleResult:
    """Final images (B, C, H, W) in [-1, 1]; ``stopped`` when a callback ended the run early
    (then ``images`` is the last mu0 estimate)."""

    images: torch.Tensor
    steps_done: int
    stopped: bool = False
    records: list = field(default_factory=list)


def run_sampler(denoiser, x_input, config: SamplerConfig, seeds, callback=None, keep_records=False) -> SampleResult:
    """Drain :func:`guided_steps`; ``callback(record)`` returning True stops after that step."""
    record, records = None, []
    for record in guided_steps(denoiser, x_input, config, seeds):
        if keep_records:
            records.append(record)
        if callback is not None and callback(record):
            return SampleResult(record.x0_hat, record.step + 1, True, records)
    if record is None:
        raise AnomsynthError("the sampler ran no step")
    return SampleResult(record.x_next, record.total_steps, False, records)


def sample_unguided(denoiser: Denoiser, n: int, steps: int = 50, seed: int = 0, sampler: str = "ddim") -> torch.Tensor:
    """n unguided samples (n, 3, H, W) in [0, 1] at the model's resolution."""
    if denoiser.image_size is None:
        raise AnomsynthError("this denoiser has no image size; sample with guided_steps directly")
    shape = (n, 3, *denoiser.image_size)
    blank = torch.zeros(shape, device=denoiser.device)
    config = SamplerConfig(guidance="none", sampler=sampler, steps=steps)
    with torch.no_grad():
        result = run_sampler(denoiser, blank, config, [seed + k for k in range(n)])
    return from_model_range(result.images)
