"""Dense feature extractors behind one registry.

A :class:`FeatureExtractor` maps images ``(B, 3, H, W)`` float32 in [0, 1] to dense features
``(B, C, h, w)``. It resizes to its network's input size itself (``input_size``; ``None`` means
"the image's own size", as for ``rgb``), so ``h = input_size[0] // stride``. ``distance`` names the
score the analysis uses to compare two feature maps (see :mod:`anomsynth.analysis.score`):
``"cosine"`` for everything except ``ssim``, which compares the images themselves.

This module builds ``dinov2``, ``dino``, ``vit``, ``resnet``, ``rgb`` and ``ssim``, and lists
them with ``maskclip`` (the paper's choice) and ``clip`` (:mod:`anomsynth.analysis.clip_features`);
:mod:`anomsynth.analysis.registry` lists these with the pixel spaces (``lab``, ``texture``) and the
diffusion model's ``unet`` features.

Weights (:func:`load_features`, :mod:`anomsynth.analysis.feature_weights`): an explicit local file
first; then the local cache (Hugging Face hub cache, open_clip's ``~/.cache/clip``); then a
download, unless ``HF_HUB_OFFLINE=1``. Offline with nothing cached raises one
:class:`AnomsynthError` naming where it looked.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from anomsynth.analysis.clip_features import (
    CLIP_ARCH,
    CLIP_MEAN,
    CLIP_STD,
    ClipFeatures,
    clip_factory,
    clip_tokens,
    load_clip_visual,
    maskclip_value_path,
    resize_positional_embedding,
)
from anomsynth.analysis.extractor import FeatureExtractor
from anomsynth.analysis.feature_weights import (
    OFFLINE_ALTERNATIVES,
    hf_cached,
    hub_offline,
    load_state_dict_file,
    missing_offline,
)
from anomsynth.errors import AnomsynthError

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
            found, looked = hf_cached(hub_id, ("model.safetensors", "pytorch_model.bin"))
            if not found and hub_offline():
                raise missing_offline(name, looked)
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
    factories = {"maskclip": clip_factory(maskclip=True), "clip": clip_factory(maskclip=False)}
    factories.update({name: _timm_factory(name) for name in TIMM_SPECS})
    factories["rgb"] = _image_factory("rgb", "cosine")
    factories["rgbdiff"] = _image_factory("rgbdiff", "euclidean")  # the plain RGB difference
    factories["ssim"] = _image_factory("ssim", "ssim")
    return factories


__all__ = [  # with the names of clip_features and feature_weights, kept importable from here
    "FeatureExtractor", "ClipFeatures", "TimmFeatures", "ImageFeatures", "builtin_factories",
    "load_state_dict_file", "resize_positional_embedding", "clip_tokens", "maskclip_value_path", "hub_offline",
    "CLIP_ARCH", "CLIP_MEAN", "CLIP_STD", "OFFLINE_ALTERNATIVES", "load_clip_visual",
]
