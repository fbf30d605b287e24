"""The Denoiser: a network ``(x_t, i) -> prediction`` together with its noise schedule.

A :class:`Denoiser` turns whatever the network predicts (epsilon, v or x0) into both the noise
estimate and the clean-image estimate mu0(x_t) (:class:`Prediction`). Loaders live in
``loaders.py``; the analytic Gaussian network in ``analytic.py``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from anomsynth.diffusion.noise_schedule import NoiseSchedule, alpha_bar_at, eps_from_x0, x0_from_eps, x0_from_v
from anomsynth.errors import AnomsynthError

PREDICTIONS = ("epsilon", "v", "x0")


@dataclass
class Prediction:
    """What a denoiser says about x_t: the clean image mu0(x_t) and the noise, both (B, C, H, W)."""

    x0: torch.Tensor
    eps: torch.Tensor

    def detached(self) -> Prediction:
        return Prediction(self.x0.detach(), self.eps.detach())


class Denoiser(nn.Module):
    """A noise-predicting network with its schedule.

    ``network(x_t (B, C, H, W), i (B,) long) -> (B, C, H, W)`` predicts ``prediction``
    (``epsilon``, ``v`` or ``x0``) in the [-1, 1] image space; ``i`` is the code index t - 1.
    ``image_size`` (H, W) is the resolution the network was trained at (None: any).
    """

    def __init__(
        self,
        network: nn.Module,
        schedule: NoiseSchedule,
        prediction: str = "epsilon",
        image_size: tuple[int, int] | None = None,
        clip_x0: bool = True,
        spec: dict | None = None,
        description: str = "",
    ):
        super().__init__()
        if prediction not in PREDICTIONS:
            raise AnomsynthError(f"unknown prediction type {prediction!r}; choose one of {', '.join(PREDICTIONS)}")
        self.network = network
        self.schedule = schedule
        self.prediction = prediction
        self.image_size = tuple(image_size) if image_size is not None else None
        self.clip_x0 = clip_x0
        self.spec = spec or {}
        self.description = description
        self.autocast = False  # bfloat16 autocast of the network on CUDA when True

    @property
    def device(self) -> torch.device:
        for tensor in self.network.parameters():
            return tensor.device
        for tensor in self.network.buffers():
            return tensor.device
        return torch.device("cpu")

    def forward(self, x_t: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        index = torch.as_tensor(index, device=x_t.device, dtype=torch.long).expand(x_t.shape[0])
        if self.autocast and x_t.is_cuda:
            with torch.autocast("cuda", dtype=torch.bfloat16):
                return self.network(x_t, index).float()
        return self.network(x_t, index)

    def predict(self, x_t: torch.Tensor, index: torch.Tensor | int) -> Prediction:
        """mu0(x_t) and eps(x_t) from one network call (not clipped; differentiable in x_t)."""
        index = torch.as_tensor(index, device=x_t.device, dtype=torch.long).expand(x_t.shape[0])
        output = self(x_t, index)
        alpha_bar = alpha_bar_at(self.schedule, index.cpu()).to(x_t.device)
        if self.prediction == "epsilon":
            return Prediction(x0=x0_from_eps(x_t, output, alpha_bar), eps=output)
        x0 = x0_from_v(x_t, output, alpha_bar) if self.prediction == "v" else output
        return Prediction(x0=x0, eps=eps_from_x0(x_t, x0, alpha_bar))
