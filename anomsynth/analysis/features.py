"""Dense feature extractors behind one registry.

A :class:`FeatureExtractor` maps images ``(B, 3, H, W)`` float32 in [0, 1] to dense features
``(B, C, h, w)``. It resizes to its network's input size itself (``input_size``; ``None`` means
"the image's own size", as for ``rgb``), so ``h = input_size[0] // stride``. ``distance`` names the
score the analysis uses to compare two feature maps (see :mod:`anomsynth.analysis.score`):
``"cosine"`` for everything except ``ssim``, which compares the images themselves.

This module builds ``maskclip`` (the paper's choice), ``clip``, ``dinov2``, ``dino``, ``vit``,
``resnet``, ``rgb`` and ``ssim``; :mod:`anomsynth.analysis.registry` lists them with the
pixel spaces (``lab``, ``texture``) and the diffusion model's ``unet`` features.

Weights (:func:`load_features`): an explicit local file first; then the local cache (Hugging Face
hub cache, open_clip's ``~/.cache/clip``); then a download, unless ``HF_HUB_OFFLINE=1``. Offline
with nothing cached raises one :class:`AnomsynthError` naming where it looked.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from anomsynth.analysis.extractor import FeatureExtractor
from anomsynth.errors import AnomsynthError

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
OFFLINE_ALTERNATIVES = "unet, rgb, ssim"


# --------------------------------------------------------------------------------------------
# Weight resolution: explicit file -> cache -> download (online only)


def hub_offline() -> bool:
    """True when ``HF_HUB_OFFLINE`` is set to a true value (read at call time)."""
    return os.environ.get("HF_HUB_OFFLINE", "0").strip().upper() in {"1", "ON", "YES", "TRUE"}


def _hf_cached(repo_id: str, filenames: tuple[str, ...]) -> tuple[str | None, list[str]]:
    """Return (first cached file or None, the locations looked at) in the HF hub cache."""
    from huggingface_hub import constants, try_to_load_from_cache

    looked = []
    for filename in filenames:
        found = try_to_load_from_cache(repo_id=repo_id, filename=filename)
        if isinstance(found, str) and os.path.isfile(found):
            return found, looked
        folder = "models--" + repo_id.replace("/", "--")
        looked.append(os.path.join(constants.HF_HUB_CACHE, folder, "snapshots", "*", filename))
    return None, looked


def _missing_offline(name: str, looked: list[str]) -> AnomsynthError:
    return AnomsynthError(
        f"no weights for features {name!r} offline (HF_HUB_OFFLINE=1): looked in {'; '.join(looked)}; "
        f"pass --weights FILE, unset HF_HUB_OFFLINE to download, or use offline features "
        f"({OFFLINE_ALTERNATIVES})"
    )


def load_state_dict_file(path: str) -> dict[str, torch.Tensor]:
    """Read a safetensors / torch (weights_only) / TorchScript checkpoint as a flat state dict.

    Unwraps ``{"state_dict": ...}`` / ``{"model": ...}`` wrappers and a ``module.`` prefix.
    """
    if path.endswith(".safetensors"):
        from safetensors.torch import load_file

        state = load_file(path)
    else:
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as error:  # TorchScript archives (OpenAI's ViT-B-16.pt) are not pickles
            try:
                state = torch.jit.load(path, map_location="cpu").state_dict()
            except Exception:
                raise AnomsynthError(f"cannot read weights file {path}: {type(error).__name__}") from None
    for key in ("state_dict", "model", "module"):
        if isinstance(state, dict) and key in state and isinstance(state[key], dict):
            state = state[key]
    if not isinstance(state, dict):
        raise AnomsynthError(f"weights file {path} holds no state dict")
    if state and all(k.startswith("module.") for k in state):
        state = {k[len("module."):]: v for k, v in state.items()}
    return state


# --------------------------------------------------------------------------------------------
# CLIP (open_clip ViT-B-16, OpenAI weights): maskclip and plain clip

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
    found, looked = _hf_cached(CLIP_HF_REPO, CLIP_HF_FILES)
    if found:
        return found
    url_cache = os.path.expanduser("~/.cache/clip/ViT-B-16.pt")
    if os.path.isfile(url_cache):
        return url_cache
    looked.append(url_cache)
    if hub_offline():
        raise _missing_offline("maskclip/clip", looked)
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


def _clip_factory(maskclip: bool):
    def factory(weights=None, device="cpu", input_size=(224, 224), quick_gelu=True):
        return ClipFeatures(load_clip_visual(weights, quick_gelu), maskclip, input_size, device)

    return factory


# --------------------------------------------------------------------------------------------
# timm backbones: dinov2, dino, vit, resnet


@dataclass(frozen=True)
class TimmSpec:
    model: str  # timm name with pretrained tag
    kind: str  # "vit" (patch tokens) or "cnn" (last conv stage)
    input_size: tuple[int, int] = (224, 224)


TIMM_SPECS = {
    "dinov2": TimmSpec("vit_base_patch14_dinov2.lvd142m", "vit"),
    "dino": TimmSpec("vit_base_patch16_224.dino", "vit"),
    "vit": TimmSpec("vit_base_patch16_224.augreg2_in21k_ft_in1k", "vit"),
    "resnet": TimmSpec("resnet50.a1_in1k", "cnn"),
}


class TimmFeatures(FeatureExtractor):
    """ViT patch tokens (prefix tokens dropped, final norm applied) or a CNN's last stage:
    ``(B, 3, H, W)`` -> ``(B, C, s/stride, s/stride)``."""

    def __init__(self, name: str, model, kind: str, input_size, device="cpu"):
        self.name, self.kind = name, kind
        self.model = model.eval().to(device)
        self.device = torch.device(device)
        self.input_size = tuple(input_size)
        cfg = getattr(model, "pretrained_cfg", {}) or {}
        self.mean = tuple(cfg.get("mean", (0.485, 0.456, 0.406)))
        self.std = tuple(cfg.get("std", (0.229, 0.224, 0.225)))
        if kind == "vit":
            self.stride = int(model.patch_embed.patch_size[0])
        else:
            self.stride = int(model.feature_info.reduction()[-1])

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        pixels = self.prepare(images, self.mean, self.std)
        if self.kind == "cnn":
            return self.model(pixels)[-1]
        tokens = self.model.forward_features(pixels)[:, self.model.num_prefix_tokens:]
        h, w = self.input_size[0] // self.stride, self.input_size[1] // self.stride
        return tokens.transpose(1, 2).reshape(tokens.shape[0], -1, h, w)


def _timm_factory(name: str):
    spec = TIMM_SPECS[name]

    def factory(weights=None, device="cpu", input_size=spec.input_size):
        import timm

        kwargs = dict(features_only=True, out_indices=(-1,)) if spec.kind == "cnn" else dict(img_size=tuple(input_size))
        if weights is not None:
            overlay = dict(file=weights)
        else:
            hub_id = timm.models.get_pretrained_cfg(spec.model).hf_hub_id
            found, looked = _hf_cached(hub_id, ("model.safetensors", "pytorch_model.bin"))
            if not found and hub_offline():
                raise _missing_offline(name, looked)
            overlay = dict(file=found) if found else None
        try:
            model = timm.create_model(spec.model, pretrained=True, pretrained_cfg_overlay=overlay, **kwargs)
        except (RuntimeError, OSError, ValueError, KeyError) as error:
            where = weights or "the Hugging Face hub"
            raise AnomsynthError(f"cannot load {spec.model} weights from {where} ({type(error).__name__})") from None
        return TimmFeatures(name, model, spec.kind, input_size, device)

    return factory


# --------------------------------------------------------------------------------------------
# Offline, weight-free: rgb and ssim


class ImageFeatures(FeatureExtractor):
    """The image itself as 3-channel features at its own size: ``(B, 3, H, W)`` -> same.

    ``distance="ssim"`` makes the analysis score it with 1 - SSIM instead of cosine distance.
    """

    stride = 1
    input_size = None

    def __init__(self, name: str, distance: str, device="cpu"):
        self.name, self.distance, self.device = name, distance, torch.device(device)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return images.clone()


def _image_factory(name: str, distance: str):
    def factory(weights=None, device="cpu"):
        return ImageFeatures(name, distance, device)

    return factory



def builtin_factories() -> dict[str, Callable[..., FeatureExtractor]]:
    """The network and pixel extractors of this module, by registry name."""
    factories = {"maskclip": _clip_factory(maskclip=True), "clip": _clip_factory(maskclip=False)}
    factories.update({name: _timm_factory(name) for name in TIMM_SPECS})
    factories["rgb"] = _image_factory("rgb", "cosine")
    factories["rgbdiff"] = _image_factory("rgbdiff", "euclidean")  # the plain RGB difference
    factories["ssim"] = _image_factory("ssim", "ssim")
    return factories


__all__ = [
    "FeatureExtractor", "ClipFeatures", "TimmFeatures", "ImageFeatures", "builtin_factories",
    "load_state_dict_file", "resize_positional_embedding", "clip_tokens", "maskclip_value_path", "hub_offline",
]
