"""What would the model put here? Re-synthesise a masked region and keep the rest (RePaint-style).

Guided editing (``edit.py``) lets the model see the whole image, anomaly included; inpainting hides
the masked region from it. At every reverse step from level i to j the region outside the mask is
replaced by the input noised to level j, q(x_j | x_input), so the model only ever fills the mask;
each step is repeated ``resample`` times, the result re-noised from j back to i in between, so the
new content agrees with the kept part (Lugmayr et al., "RePaint", CVPR 2022, the resampling
schedule with jump length 1). DDIM steps; the region outside the mask comes back exactly.

Uses: the edit-quality ceiling with the anomaly's true mask (``experiments/edit_quality.py
--modes inpaint-oracle``: how much of an anomaly the model removes when it is not shown it), and
``python -m anomsynth inpaint IMAGE --mask MASK``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from anomsynth.diffusion.denoiser import Denoiser
from anomsynth.diffusion.edit_config import check_eta, check_t_start, start_index
from anomsynth.diffusion.noise_schedule import alpha_bar_at, q_sample
from anomsynth.diffusion.reverse_steps import make_step
from anomsynth.diffusion.sampler import draw_noise, make_generators, timestep_indices
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import from_model_range, resize, to_model_range

MAX_RESAMPLE = 20


@dataclass(frozen=True)
class InpaintConfig:
    """Settings of an inpainting run (DDIM)."""

    steps: int = 10  # reverse steps from t_start (pure noise by default) to 0
    resample: int = 4  # RePaint's r: each step done r times, re-noised in between (1: no resampling)
    eta: float = 0.0  # DDIM eta
    t_start: int | None = None  # None: the mask starts from pure noise at T
    seed: int = 0

    def validate(self, timesteps: int | None = None) -> None:
        if self.steps < 1:
            raise AnomsynthError(f"inpainting steps must be at least 1, got {self.steps}")
        if not 1 <= self.resample <= MAX_RESAMPLE:
            raise AnomsynthError(f"resample must be between 1 and {MAX_RESAMPLE}, got {self.resample}")
        check_eta(self.eta)
        if timesteps is not None:
            check_t_start(self.t_start, timesteps)


def keep_outside(x_model: torch.Tensor, x_known: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``mask * x_model + (1 - mask) * x_known``: (B, C, H, W) each, mask (B, 1, H, W) in [0, 1]."""
    return mask * x_model + (1.0 - mask) * x_known


def renoise(x_j: torch.Tensor, a_i: float, a_j: float, noise: torch.Tensor) -> torch.Tensor:
    """One forward jump from level j back to i (a = alpha_bar): sqrt(a_i / a_j) x_j + sqrt(1 - a_i / a_j) z."""
    ratio = a_i / a_j
    return math.sqrt(ratio) * x_j + math.sqrt(1.0 - ratio) * noise


def inpaint_model_range(denoiser: Denoiser, x_input: torch.Tensor, mask: torch.Tensor, config: InpaintConfig,
                        seeds: int | Sequence[int]) -> torch.Tensor:
    """Inpaint ``x_input`` (B, 3, h, w) in [-1, 1] where ``mask`` (B, 1, h, w) is 1 -> (B, 3, h, w).

    Outside the mask the result is ``x_input`` itself; a soft mask blends. Needs no gradients.
    """
    if mask.shape[0] != x_input.shape[0] or mask.shape[1] != 1 or mask.shape[-2:] != x_input.shape[-2:]:
        raise AnomsynthError(f"mask must be (B, 1, H, W) = ({x_input.shape[0]}, 1, {x_input.shape[-2]}, "
                             f"{x_input.shape[-1]}), got {tuple(mask.shape)}")
    schedule = denoiser.schedule
    config.validate(schedule.timesteps)
    start = start_index(config.t_start, schedule.timesteps)
    indices = timestep_indices(start, config.steps)
    scheduler = make_step("ddim", schedule, denoiser.clip_x0, config.eta)
    generators = make_generators(seeds, x_input.shape[0])
    mask = mask.to(x_input)
    x = q_sample(x_input, draw_noise(x_input.shape, generators, x_input), alpha_bar_at(schedule, start))
    for step, i in enumerate(indices):
        j = indices[step + 1] if step + 1 < len(indices) else -1
        repeats = config.resample if j >= 0 else 1  # the last step (to the clean image) once
        for r in range(repeats):
            with torch.no_grad():
                prediction = denoiser.predict(x, i).detached()
            noise = draw_noise(x.shape, generators, x) if scheduler.noise_std(i, j) > 0 else None
            x_model = scheduler.step(x, prediction, i, j, None, noise)
            known = (
                x_input if j < 0 else q_sample(x_input, draw_noise(x.shape, generators, x), alpha_bar_at(schedule, j))
            )
            x_j = keep_outside(x_model, known, mask)
            if r + 1 < repeats:
                a_i, a_j = scheduler.alpha_bars(i, j)
                x = renoise(x_j, a_i, a_j, draw_noise(x.shape, generators, x))
            else:
                x = x_j
    return x


@dataclass
class InpaintResult:
    inpainted: list[torch.Tensor]  # each (3, H, W) in [0, 1]: the input away from the mask, the model's fill on it
    inpainted_model: torch.Tensor  # (B, 3, h, w) in [0, 1] at the model's resolution
    masks_model: torch.Tensor  # (B, 1, h, w) the masks as the model used them
    seconds: float = 0.0  # the sampler's time


def inpaint_images(denoiser: Denoiser, images: Sequence[torch.Tensor], masks: Sequence[torch.Tensor],
                   config: InpaintConfig = InpaintConfig(), seeds: Sequence[int] | None = None,
                   dilate: int = 1) -> InpaintResult:
    """Inpaint images ((3, H, W) in [0, 1], any sizes) where their masks ((H, W) bool / float) are set.

    The mask is taken to the model's resolution (a model pixel is masked where any of its input
    pixels is) and grown by ``dilate`` model pixels, so the fill covers the object's edge. The
    result at the input's size blends the fill (upscaled) and the input with the model-size mask
    upscaled bilinearly: the input itself away from the mask, the fill over it, a soft edge in the
    grown ring.
    """
    images, masks = list(images), list(masks)
    if not images or len(images) != len(masks):
        raise AnomsynthError(f"need one mask per image: {len(images)} images, {len(masks)} masks")
    if dilate < 0:
        raise AnomsynthError(f"dilate must be >= 0, got {dilate}")
    size = denoiser.image_size or tuple(images[0].shape[-2:])
    small, small_masks = [], []
    for image, mask in zip(images, masks):
        mask = torch.as_tensor(mask).float()
        if image.ndim != 3 or image.shape[0] != 3:
            raise AnomsynthError(f"images must be (3, H, W), got {tuple(image.shape)}")
        if tuple(mask.shape) != tuple(image.shape[-2:]):
            raise AnomsynthError(f"mask is {tuple(mask.shape)} but its image is {tuple(image.shape[-2:])}")
        small.append(resize(image.float(), size))
        small_masks.append(F.adaptive_max_pool2d(mask[None, None], size)[0])  # the identity at the model's size
    batch = torch.stack(small).to(denoiser.device)
    mask_model = torch.stack(small_masks).to(batch)
    if dilate:
        mask_model = F.max_pool2d(mask_model, 2 * dilate + 1, 1, dilate)
    seeds = [config.seed + k for k in range(len(images))] if seeds is None else list(seeds)
    started = time.perf_counter()
    filled = from_model_range(inpaint_model_range(denoiser, to_model_range(batch), mask_model, config, seeds)).cpu()
    seconds = time.perf_counter() - started
    full = []
    for k, image in enumerate(images):
        inside = F.interpolate(mask_model[k:k + 1].cpu(), size=tuple(image.shape[-2:]), mode="bilinear",
                               align_corners=False)[0]  # a soft edge over the grown ring
        full.append(keep_outside(resize(filled[k], tuple(image.shape[-2:])), image.float().cpu(), inside))
    return InpaintResult(full, filled, mask_model.cpu(), seconds)
