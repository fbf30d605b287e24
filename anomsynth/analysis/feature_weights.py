"""Weights of the feature networks: an explicit local file first; then the local cache (Hugging
Face hub cache); then a download, unless ``HF_HUB_OFFLINE=1``. Offline with nothing cached, one
:class:`AnomsynthError` names where it looked and the offline alternatives.
"""

from __future__ import annotations

import os

import torch

from anomsynth.errors import AnomsynthError

OFFLINE_ALTERNATIVES = "unet, rgb, ssim"  # feature spaces that need no download


def hub_offline() -> bool:
    """True when ``HF_HUB_OFFLINE`` is set to a true value (read at call time)."""
    return os.environ.get("HF_HUB_OFFLINE", "0").strip().upper() in {"1", "ON", "YES", "TRUE"}


def hf_cached(repo_id: str, filenames: tuple[str, ...]) -> tuple[str | None, list[str]]:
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


def missing_offline(name: str, looked: list[str]) -> AnomsynthError:
    """The one error for features with no weights offline."""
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
