"""Dense CLIP features (open_clip ViT-B-16, OpenAI weights): ``maskclip`` (the paper's choice,
MaskCLIP's value path of the last block) and plain ``clip`` (last-layer patch tokens)."""

from __future__ import annotations

import logging
import os

import torch
import torch.nn.functional as F

from anomsynth.analysis.extractor import FeatureExtractor
from anomsynth.analysis.feature_weights import (
    OFFLINE_ALTERNATIVES,
    hf_cached,
    hub_offline,
    load_state_dict_file,
    missing_offline,
)
from anomsynth.errors import AnomsynthError

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
CLIP_ARCH = "ViT-B-16"
CLIP_HF_REPO = "timm/vit_base_patch16_clip_224.openai"
CLIP_HF_FILES = ("open_clip_model.safetensors", "open_clip_pytorch_model.bin")


def resize_positional_embedding(pos: torch.Tensor, old_grid: tuple[int, int],
                                new_grid: tuple[int, int]) -> torch.Tensor:
    """``(1 + gh*gw, D)`` class + grid positional embedding -> ``(1 + nh*nw, D)`` (bicubic)."""
    if tuple(old_grid) == tuple(new_grid):
        return pos
    cls, grid = pos[:1], pos[1:]
    dim = grid.shape[-1]
    grid = grid.reshape(1, old_grid[0], old_grid[1], dim).permute(0, 3, 1, 2)
    grid = F.interpolate(grid, size=tuple(new_grid), mode="bicubic", align_corners=False)
    return torch.cat([cls, grid.permute(0, 2, 3, 1).reshape(-1, dim)], dim=0)


def clip_tokens(visual, pixels: torch.Tensor, stop_before_last: bool) -> torch.Tensor:
    """Run an open_clip VisionTransformer up to its last block.

    ``pixels (B, 3, H, W)`` normalised, H and W multiples of the patch size. Returns tokens
    ``(B, 1 + h*w, D)`` after every block but the last (``stop_before_last``) or after all.
    """
    x = visual.conv1(pixels)  # (B, D, h, w)
    grid = tuple(x.shape[-2:])
    x = x.flatten(2).transpose(1, 2)  # (B, h*w, D)
    cls = visual.class_embedding.to(x.dtype).view(1, 1, -1).expand(x.shape[0], 1, -1)
    x = torch.cat([cls, x], dim=1)
    x = x + resize_positional_embedding(visual.positional_embedding, visual.grid_size, grid).to(x.dtype)
    x = visual.ln_pre(x)
    blocks = visual.transformer.resblocks
    batch_first = getattr(visual.transformer, "batch_first", True)
    if not batch_first:
        x = x.transpose(0, 1)
    for block in blocks[:-1] if stop_before_last else blocks:
        x = block(x)
    return x if batch_first else x.transpose(0, 1)


def maskclip_value_path(block, x: torch.Tensor) -> torch.Tensor:
    """MaskCLIP's last block: ``out_proj(v(ln_1(x)))``: value path only, no attention mixing,
    no residual, no MLP. ``x (B, N, D)`` -> ``(B, N, D)``."""
    attn = block.attn
    dim = x.shape[-1]
    w_v = attn.in_proj_weight[2 * dim:]
    b_v = attn.in_proj_bias[2 * dim:] if attn.in_proj_bias is not None else None
    v = F.linear(block.ln_1(x), w_v, b_v)
    return block.ls_1(attn.out_proj(v))


class ClipFeatures(FeatureExtractor):
    """Dense CLIP features: ``(B, 3, H, W)`` -> ``(B, 512, s/16, s/16)`` at input size ``s``.

    ``maskclip=True`` follows MaskCLIP (value path of the last block); ``False`` gives the plain
    last-layer patch tokens. Both end with ``ln_post`` and ``proj`` and drop the class token.
    """

    def __init__(self, visual, maskclip: bool, input_size=(224, 224), device="cpu"):
        self.name = "maskclip" if maskclip else "clip"
        self.model = visual.eval().to(device)
        self.maskclip = maskclip
        self.device = torch.device(device)
        patch = visual.conv1.kernel_size
        self.stride = int(patch[0])
        size = (input_size, input_size) if isinstance(input_size, int) else tuple(input_size)
        if size[0] % patch[0] or size[1] % patch[1]:
            raise AnomsynthError(f"CLIP input size {size} must be a multiple of the patch size {patch[0]}")
        self.input_size = size

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        visual = self.model
        pixels = self.prepare(images, CLIP_MEAN, CLIP_STD)
        if self.maskclip:
            x = clip_tokens(visual, pixels, stop_before_last=True)
            x = maskclip_value_path(visual.transformer.resblocks[-1], x)
        else:
            x = clip_tokens(visual, pixels, stop_before_last=False)
        x = visual.ln_post(x[:, 1:]) @ visual.proj  # (B, h*w, 512)
        h, w = self.input_size[0] // self.stride, self.input_size[1] // self.stride
        return x.transpose(1, 2).reshape(x.shape[0], -1, h, w)


def _clip_weights_file() -> str:
    """Cached OpenAI ViT-B-16 file, else a download (online), else the offline error."""
    found, looked = hf_cached(CLIP_HF_REPO, CLIP_HF_FILES)
    if found:
        return found
    url_cache = os.path.expanduser("~/.cache/clip/ViT-B-16.pt")
    if os.path.isfile(url_cache):
        return url_cache
    looked.append(url_cache)
    if hub_offline():
        raise missing_offline("maskclip/clip", looked)
    import open_clip

    cfg = open_clip.pretrained.get_pretrained_cfg(CLIP_ARCH, "openai")
    try:
        return open_clip.pretrained.download_pretrained(cfg)
    except Exception as error:
        raise AnomsynthError(f"could not download CLIP ViT-B-16 weights ({type(error).__name__}); "
                             f"pass --weights FILE or use offline features ({OFFLINE_ALTERNATIVES})") from None


def load_clip_visual(weights: str | None, quick_gelu: bool = True):
    """open_clip ViT-B-16 vision tower with weights from a file (full CLIP or ``visual.*`` only).

    ``quick_gelu=True`` matches OpenAI's weights (they were trained with QuickGELU).
    """
    import open_clip

    path = weights if weights is not None else _clip_weights_file()
    logging.disable(logging.WARNING)  # open_clip warns "initialized randomly"; we load next
    try:
        model = open_clip.create_model(CLIP_ARCH, pretrained=None, force_quick_gelu=quick_gelu)
    finally:
        logging.disable(logging.NOTSET)
    visual = model.visual
    state = load_state_dict_file(path)
    if any(k.startswith("visual.") for k in state):
        state = {k[len("visual."):]: v for k, v in state.items() if k.startswith("visual.")}
    try:
        visual.load_state_dict(state, strict=True)
    except RuntimeError as error:
        first = str(error).splitlines()[1].strip() if len(str(error).splitlines()) > 1 else str(error)
        raise AnomsynthError(f"{path} is not an open_clip {CLIP_ARCH} checkpoint ({first[:160]})") from None
    return visual


def clip_factory(maskclip: bool):
    """The registry factory of ``maskclip`` (True) or ``clip``."""
    def factory(weights=None, device="cpu", input_size=(224, 224), quick_gelu=True):
        return ClipFeatures(load_clip_visual(weights, quick_gelu), maskclip, input_size, device)

    return factory
