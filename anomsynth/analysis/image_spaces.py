"""Weight-free feature spaces computed from the pixels: CIELAB colour and local texture.

Both compare the input and the edit *at the edit's resolution* (see ``AnalyzerConfig.compare_at``),
since the edit of a small model carries no detail finer than its own grid; their distance is the
Euclidean one (``distance = "euclidean"``), not the cosine.

* ``lab``: CIELAB (L*, a*, b*) / 100, lightly smoothed (Gaussian, 0.7 px: the edit's own blur
  is then not a change), so the distance is the CIE76 colour difference Delta E / 100.
* ``texture``: log local gradient energy of L* at two window sizes (3 and 7 px) and the log local
  standard deviation of L* (5 px): it sees a pattern that differs in structure where the colour
  averages agree (a checkerboard in grass colours).
"""

from __future__ import annotations

import numpy as np
import torch
from scipy import ndimage

from anomsynth.analysis.extractor import FeatureExtractor


def lab_channels(images: torch.Tensor) -> torch.Tensor:
    """``(B, 3, H, W)`` RGB in [0, 1] -> ``(B, 3, H, W)`` CIELAB / 100 (L* in [0, 1])."""
    from skimage.color import rgb2lab

    rgb = images.detach().float().clamp(0, 1).permute(0, 2, 3, 1).cpu().numpy()
    lab = np.stack([rgb2lab(x) for x in rgb]) / 100.0
    return torch.from_numpy(lab.astype(np.float32)).permute(0, 3, 1, 2).contiguous()


def texture_channels(lightness: np.ndarray) -> np.ndarray:
    """``(H, W)`` L* in [0, 1] -> ``(3, H, W)``: log1p of the local mean gradient magnitude over 3
    and 7 px windows, and log1p of the local standard deviation over 5 px."""
    gradient = np.hypot(ndimage.sobel(lightness, 0), ndimage.sobel(lightness, 1))
    mean = ndimage.uniform_filter(lightness, 5)
    std = np.sqrt(np.maximum(ndimage.uniform_filter(lightness ** 2, 5) - mean ** 2, 0.0))
    return np.log1p(np.stack([ndimage.uniform_filter(gradient, 3), ndimage.uniform_filter(gradient, 7), 4.0 * std]))


class LabFeatures(FeatureExtractor):
    """``(B, 3, H, W)`` -> CIELAB / 100 at the image's own size, Gaussian-smoothed by ``blur`` px;
    Euclidean distance = Delta E / 100. ``blur=0.7`` was chosen on validation scenes
    (docs/experiments/analysis-defaults.md)."""

    stride, input_size, distance = 1, None, "euclidean"

    def __init__(self, device="cpu", blur: float = 0.7):
        self.name, self.device, self.blur = "lab", torch.device(device), float(blur)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        lab = lab_channels(images).numpy()
        if self.blur > 0:
            lab = ndimage.gaussian_filter(lab, (0, 0, self.blur, self.blur))
        return torch.from_numpy(np.ascontiguousarray(lab, dtype=np.float32)).to(self.device)


class TextureFeatures(FeatureExtractor):
    """``(B, 3, H, W)`` -> ``(B, 3, H, W)`` local texture statistics of L* (see the module doc)."""

    stride, input_size, distance = 1, None, "euclidean"

    def __init__(self, device="cpu"):
        self.name, self.device = "texture", torch.device(device)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        lightness = lab_channels(images)[:, 0].numpy().astype(np.float64)
        out = np.stack([texture_channels(x) for x in lightness]).astype(np.float32)
        return torch.from_numpy(out).to(self.device)


def lab_factory(weights=None, device="cpu", blur: float = 0.7) -> LabFeatures:
    return LabFeatures(device, blur)


def texture_factory(weights=None, device="cpu") -> TextureFeatures:
    return TextureFeatures(device)
