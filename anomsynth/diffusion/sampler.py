"""Guided reverse diffusion (DDPM ancestral and DDIM), one step at a time.

:func:`guided_steps` is a generator: it yields a :class:`StepRecord` after every reverse step,
so callers (progress bars, the app's live view, Rerun) observe the loop without touching it, and
stop it by not asking for the next step. :func:`run_sampler` drains it and returns the result.

The step math lives in ``reverse_steps.py`` (DDPM / DDIM step objects), the guidance in the
``Guidance`` hook of ``guidance.py``, and which sampler x evaluation point x spacing is allowed
in the table of ``edit_config.py``. One step from index i to j (j = -1: clean), by evaluation point:

* ``x_t``: g = grad log r at (x_i, i), reusing the step's own denoiser call, applied as a score
  correction eps' = eps - sqrt(1 - a_i) g before the ordinary step (any sampler, any spacing).
* ``mean`` (the authors, DDPM over every timestep): x' = the step's posterior mean (level j),
  g at (x', j) (mu0-based modes run the denoiser once more there), x_j = x' + Sigma g + sqrt(Sigma) z.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from anomsynth.diffusion.denoiser import Denoiser
from anomsynth.diffusion.edit_config import SamplerConfig, check_combination, start_index
from anomsynth.diffusion.guidance import Guidance, get_guidance
from anomsynth.diffusion.noise_schedule import alpha_bar_at, q_sample
from anomsynth.diffusion.reverse_steps import DDPMStep, ReverseStep, make_step
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import from_model_range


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
    shift_scale: float  # c: x_next = unguided update + c * g (before clipping)
    x_next: torch.Tensor

    @property
    def t(self) -> int:
        return self.index + 1


def timestep_indices(start_index: int, steps: int | None) -> list[int]:
    """Descending code indices from ``start_index`` to 0, ``steps`` of them evenly spaced
    (all of them when steps is None or too large)."""
    if steps is None or steps >= start_index + 1:
        return list(range(start_index, -1, -1))
    grid = np.round(np.linspace(start_index, 0, steps)).astype(int)
    return sorted(set(grid.tolist()), reverse=True)


def guide_at_x_t(scheduler: ReverseStep, guidance: Guidance, denoiser: Denoiser, x: torch.Tensor, i: int, j: int,
                 noise: torch.Tensor | None):
    """g at (x_i, i) from the step's own forward, as a score correction -> (x0_hat, g, x_next, c)."""
    with torch.set_grad_enabled(guidance.needs_graph):
        source = x.detach().requires_grad_(guidance.needs_graph)
        prediction = denoiser.predict(source, i)
    g = guidance.grad(source, i, prediction)
    prediction = prediction.detached()
    x_next = scheduler.step(x, prediction, i, j, g if guidance.active else None, noise)
    return scheduler.clip(prediction.x0), g, x_next, scheduler.shift_scale(i, j)


def guide_at_mean(scheduler: DDPMStep, guidance: Guidance, denoiser: Denoiser, x: torch.Tensor, i: int, j: int,
                  noise: torch.Tensor | None):
    """The authors' rule: g at the posterior mean mu (level j), x_j = mu + Sigma g + sqrt(Sigma) z."""
    with torch.no_grad():
        prediction = denoiser.predict(x, i)
    mean = scheduler.update(x, scheduler.clip(prediction.x0), i, j)
    g = guidance.grad(mean, j)
    x_next = mean + scheduler.variance(i, j) * g
    if noise is not None:
        x_next = x_next + scheduler.noise_std(i, j) * noise
    return scheduler.clip(prediction.x0), g, x_next, scheduler.variance(i, j)


GUIDED_UPDATES = {"x_t": guide_at_x_t, "mean": guide_at_mean}


def draw_noise(shape: Sequence[int], generators: list[torch.Generator], like: torch.Tensor) -> torch.Tensor:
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
    start = start_index(config.t_start, schedule.timesteps)
    indices = timestep_indices(start, config.resolved_steps)
    if config.guidance != "none":
        check_combination(config.sampler, config.evaluate_at, every_timestep=len(indices) == start + 1)
    scheduler = make_step(config.sampler, schedule, denoiser.clip_x0, config.eta)
    lam = torch.full((x_input.shape[0],), float(config.lam), device=x_input.device, dtype=x_input.dtype)
    guidance = Guidance(get_guidance(config.guidance), denoiser, x_input, lam, config.robust_scale)
    update = GUIDED_UPDATES[config.evaluate_at] if guidance.active else guide_at_x_t
    generators = make_generators(seeds, x_input.shape[0])
    noise = draw_noise(x_input.shape, generators, x_input)
    x = noise if config.t_start is None else q_sample(x_input, noise, alpha_bar_at(schedule, start))
    for step, i in enumerate(indices):
        j = indices[step + 1] if step + 1 < len(indices) else -1
        noise = draw_noise(x.shape, generators, x) if scheduler.noise_std(i, j) > 0 else None
        x0_hat, grad, x_next, shift = update(scheduler, guidance, denoiser, x, i, j, noise)
        if not (torch.isfinite(x_next).all() and torch.isfinite(grad).all()):
            raise AnomsynthError(
                f"guidance produced NaN/inf at step {step + 1} of {len(indices)} (t = {i + 1}); "
                f"lower the strength (lam = {config.lam:.3g})"
            )
        x_next = x_next.detach()
        yield StepRecord(step, len(indices), i, j, x.detach(), x0_hat, grad, grad.flatten(1).norm(dim=1), shift, x_next)
        x = x_next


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
