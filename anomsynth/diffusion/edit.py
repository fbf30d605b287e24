"""Editing images of any size with a denoiser: resize in, guided sampling, resize out.

This is the synthesis half of the method behind one call; the CLI's ``edit`` command, the
detector pipeline and the app all use :func:`edit_images`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from anomsynth.diffusion.denoiser import Denoiser
from anomsynth.diffusion.edit_config import EditConfig
from anomsynth.diffusion.sampler import StepRecord, run_sampler
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import from_model_range, resize, to_model_range


def detail_composite(image: torch.Tensor, input_model: torch.Tensor, edited_model: torch.Tensor) -> torch.Tensor:
    """The input plus the edit's change, upsampled: ``(3, H, W)``, ``(3, h, w)`` x2 -> ``(3, H, W)``.

    ``image + bilinear(edited_model - input_model)``, clipped to [0, 1]: where the model changed
    nothing the input's own detail stays sharp, where it changed the image its content shows.
    (The analysis compares at the model's resolution and does not use it.)
    """
    change = (edited_model.float() - input_model.float())[None]
    if tuple(change.shape[-2:]) != tuple(image.shape[-2:]):
        change = F.interpolate(change, size=tuple(image.shape[-2:]), mode="bilinear", align_corners=False)
    return (image.float() + change[0].to(image.device)).clamp(0.0, 1.0)


def sample_batch(images: Sequence[torch.Tensor], seeds: Sequence[int], samples: int) -> tuple[list, list[int]]:
    """``samples`` copies of each image, image-major, with seeds ``seed .. seed + samples - 1``:
    image k's sample j is entry ``k * samples + j`` of the returned (images, seeds)."""
    images, seeds = list(images), [int(s) for s in seeds]
    if len(images) != len(seeds):
        raise AnomsynthError(f"{len(images)} images but {len(seeds)} seeds")
    return ([image for image in images for _ in range(samples)],
            [seed + j for seed in seeds for j in range(samples)])


@dataclass
class EditResult:
    edited: list[torch.Tensor]  # each (3, H, W) in [0, 1] at its input's size: the edit upscaled
    edited_model: torch.Tensor  # (B, 3, h, w) in [0, 1] at the model's resolution
    inputs_model: torch.Tensor  # (B, 3, h, w) the inputs as the model saw them
    steps_done: int
    stopped: bool = False
    records: list = field(default_factory=list)
    composites: list[torch.Tensor] = field(default_factory=list)  # each (3, H, W): see detail_composite


def edit_images(
    denoiser: Denoiser,
    images: Sequence[torch.Tensor] | torch.Tensor,
    config: EditConfig,
    seeds: Sequence[int] | None = None,
    callback: Callable[[StepRecord], bool | None] | None = None,
    keep_records: bool = False,
) -> EditResult:
    """Edit images ((3, H, W) each, any sizes, in [0, 1]) toward the model's distribution.

    Each image is resized to the model's resolution, edited, and resized back. ``seeds``
    defaults to ``config.seed + k`` for image k, so one image's result does not depend on the
    others in the batch. ``callback(record)`` sees every step; returning True stops the run.
    One edit per image: ``config.samples`` is the detector's business (:func:`sample_batch`).
    """
    images = list(images)
    if not images:
        raise AnomsynthError("no images to edit")
    for image in images:
        if image.ndim != 3 or image.shape[0] != 3:
            raise AnomsynthError(f"images must be (3, H, W), got {tuple(image.shape)}")
    size = denoiser.image_size or tuple(images[0].shape[-2:])
    device = denoiser.device
    batch = torch.stack([resize(image.float(), size) for image in images]).to(device)
    seeds = [config.seed + k for k in range(len(images))] if seeds is None else list(seeds)
    sampler_config = config.sampler_config(batch[0].numel())
    result = run_sampler(denoiser, to_model_range(batch), sampler_config, seeds, callback, keep_records)
    edited_model = from_model_range(result.images.detach().float())
    edited = [resize(edited_model[k].cpu(), tuple(image.shape[-2:])) for k, image in enumerate(images)]
    composites = [
        detail_composite(image.float().cpu(), batch[k].cpu(), edited_model[k].cpu()) for k, image in enumerate(images)
    ]
    return EditResult(edited, edited_model.cpu(), batch.cpu(), result.steps_done, result.stopped, result.records,
                      composites)
