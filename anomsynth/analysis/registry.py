"""All feature spaces by name, registered explicitly in one place.

``load_features(name, weights, device)`` builds one. Names: the networks and pixel spaces of
:mod:`anomsynth.analysis.features` (``maskclip``, ``clip``, ``dinov2``, ``dino``, ``vit``,
``resnet``, ``rgb``, ``ssim``), :mod:`anomsynth.analysis.image_spaces` (``lab``, ``texture``) and
the diffusion model's own ``unet`` features (:mod:`anomsynth.analysis.unet_features`). Add more
with :func:`register_features`.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from anomsynth.analysis import image_spaces, unet_features
from anomsynth.analysis.extractor import FeatureExtractor
from anomsynth.analysis.feature_weights import OFFLINE_ALTERNATIVES
from anomsynth.analysis.features import builtin_factories
from anomsynth.devices import AUTO, resolve_device
from anomsynth.errors import AnomsynthError

Factory = Callable[..., FeatureExtractor]
_REGISTRY: dict[str, Factory] = {
    **builtin_factories(),
    "lab": image_spaces.lab_factory,
    "texture": image_spaces.texture_factory,
    "unet": unet_features.unet_factory,
}


def register_features(name: str, factory: Factory) -> None:
    """Register ``factory(weights: str | None, device: str, **options) -> FeatureExtractor``."""
    _REGISTRY[name] = factory


def available_features() -> list[str]:
    """Names accepted by :func:`load_features`."""
    return sorted(_REGISTRY)


def load_features(name: str, weights: str | os.PathLike | None = None, device: str = "cpu",
                  **options) -> FeatureExtractor:
    """Build the extractor ``name`` with weights from ``weights`` (a file), the cache, or online,
    on ``device`` (``auto``: :func:`anomsynth.devices.resolve_device`)."""
    if name not in _REGISTRY:
        raise AnomsynthError(f"unknown features {name!r}; choose one of {', '.join(available_features())}")
    if weights is not None and not Path(weights).exists():
        raise AnomsynthError(f"weights file for features {name!r} not found: {weights} "
                             f"(offline alternatives: {OFFLINE_ALTERNATIVES})")
    device = str(resolve_device(device)) if str(device) == AUTO else device
    return _REGISTRY[name](weights=None if weights is None else str(weights), device=device, **options)
