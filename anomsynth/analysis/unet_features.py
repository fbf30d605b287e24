"""``unet`` features: the diffusion model's own decoder activations (in the spirit of DIFT,
"Emergent correspondence from image diffusion", Tang et al. 2023).

The image is brought to a small noise level t with the forward process, the denoiser runs once,
and the outputs of chosen decoder (up) blocks are read with forward hooks, L2-normalised per
block, resized to a common grid and concatenated. Input and edit use the *same* noise draws, and
the features are averaged over a few draws, so the noise itself does not look like a change.
Works offline with the built-in model; any diffusers-UNet-based denoiser qualifies.
"""

from __future__ import annotations

import threading

import torch
import torch.nn.functional as F

from anomsynth.analysis.extractor import FeatureExtractor
from anomsynth.diffusion.denoiser import Denoiser
from anomsynth.diffusion.loaders import DiffusersUNet, load_model
from anomsynth.diffusion.noise_schedule import alpha_bar_at, q_sample
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import resize, to_model_range


class UNetFeatures(FeatureExtractor):
    """Images (B, 3, H, W) in [0, 1] -> concatenated decoder features (B, C, h, w).

    ``blocks``: indices into the UNet's ``up_blocks`` (0 = coarsest); ``t``: noise level in paper
    units (1..T); ``ensemble``: noise draws averaged; the grid is that of the finest chosen block.
    """

    def __init__(self, denoiser: Denoiser, blocks=(0, 1), t: int = 60, ensemble: int = 2, seed: int = 0):
        if not isinstance(denoiser.network, DiffusersUNet):
            raise AnomsynthError(
                "unet features need a diffusers-UNet-based model (the built-in one or a diffusers folder)"
            )
        if denoiser.image_size is None:
            raise AnomsynthError("unet features need a model with a fixed image size")
        up_blocks = denoiser.network.unet.up_blocks
        if not blocks or any(not 0 <= b < len(up_blocks) for b in blocks):
            raise AnomsynthError(f"unet feature blocks must be in 0..{len(up_blocks) - 1}, got {blocks}")
        if not 1 <= t <= denoiser.schedule.timesteps:
            raise AnomsynthError(f"unet feature t must be in 1..{denoiser.schedule.timesteps}, got {t}")
        self.denoiser, self.blocks, self.t, self.ensemble, self.seed = denoiser, tuple(blocks), t, ensemble, seed
        self.name = "unet"
        self.input_size = tuple(denoiser.image_size)
        self.device = denoiser.device
        self.distance = "cosine"
        self.stride = max(1, round(self.input_size[0] / self._grid_height()))

    def _grid_height(self) -> int:
        with torch.inference_mode():
            feats = self._block_outputs(torch.zeros(1, 3, *self.input_size, device=self.device))
        return max(f.shape[-2] for f in feats)

    def _block_outputs(self, x_t: torch.Tensor, index: int = 0) -> list[torch.Tensor]:
        captured: dict[int, torch.Tensor] = {}
        up_blocks = self.denoiser.network.unet.up_blocks
        caller = threading.get_ident()  # a network shared by threads: keep only this call's activations

        def keep(block: int, output: torch.Tensor) -> None:
            if threading.get_ident() == caller:
                captured[block] = output

        hooks = [up_blocks[b].register_forward_hook(lambda m, i, o, b=b: keep(b, o)) for b in self.blocks]
        try:
            self.denoiser(x_t, torch.full((x_t.shape[0],), index, device=x_t.device))
        finally:
            for hook in hooks:
                hook.remove()
        return [captured[b] for b in self.blocks]

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x0 = to_model_range(resize(images, self.input_size))
        index = self.t - 1
        alpha_bar = alpha_bar_at(self.denoiser.schedule, index)
        generator = torch.Generator().manual_seed(self.seed)
        total = None
        for _ in range(self.ensemble):
            noise = torch.randn(x0.shape[1:], generator=generator).to(x0).expand_as(x0)  # same draw for every image
            outputs = self._block_outputs(q_sample(x0, noise, alpha_bar), index)
            size = max((o.shape[-2:] for o in outputs), key=lambda s: s[0] * s[1])
            parts = [F.interpolate(F.normalize(o.float(), dim=1), size=size, mode="bilinear", align_corners=False)
                     for o in outputs]
            feats = torch.cat(parts, dim=1)
            total = feats if total is None else total + feats
        return total / self.ensemble


def unet_factory(weights=None, device="cpu", **options):
    """``weights``: a model spec (folder of the project's format or diffusers); default: built-in."""
    return UNetFeatures(load_model(weights or "default", device), **options)

