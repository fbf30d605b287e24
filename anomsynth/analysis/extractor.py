"""The interface every dense feature extractor implements."""

from __future__ import annotations

import torch
import torch.nn.functional as F


class FeatureExtractor:
    """Images ``(B, 3, H, W)`` in [0, 1] -> features ``(B, C, h, w)``.

    Attributes: ``name``; ``stride`` (input pixels per feature cell at ``input_size``);
    ``input_size`` (``(h, w)`` the network sees, or ``None`` for the image's own size);
    ``distance`` (``"cosine"`` or ``"ssim"``); ``device``.
    """

    name: str = "base"
    stride: int = 1
    input_size: tuple[int, int] | None = None
    distance: str = "cosine"
    device: torch.device = torch.device("cpu")

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"expected images (B, 3, H, W), got {tuple(images.shape)}")
        with torch.inference_mode():
            return self.forward(images.to(self.device, torch.float32)).float()

    def forward(self, images: torch.Tensor) -> torch.Tensor:  # pragma: no cover - interface
        raise NotImplementedError

    def prepare(self, images: torch.Tensor, mean, std) -> torch.Tensor:
        """Resize ``(B, 3, H, W)`` to ``input_size`` (bilinear, antialiased) and normalise."""
        if self.input_size is not None and tuple(images.shape[-2:]) != tuple(self.input_size):
            images = F.interpolate(images, size=self.input_size, mode="bilinear",
                                   antialias=True, align_corners=False)
        mean = torch.tensor(mean, device=images.device).view(1, 3, 1, 1)
        std = torch.tensor(std, device=images.device).view(1, 3, 1, 1)
        return (images - mean) / std
