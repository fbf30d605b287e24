"""Loading and saving denoisers (:class:`~anomsynth.diffusion.denoiser.Denoiser`).

Networks come from three places:

1. the project's own format: ``model.json`` (network type and config, schedule, prediction,
   image size) + ``model.safetensors`` (weights), see :func:`save_model` / :func:`load_own_model`;
2. a diffusers ``UNet2DModel`` directory with its scheduler config (:func:`load_diffusers_model`);
3. a denoising-diffusion-pytorch Trainer checkpoint ``model-N.pt``, 1.x (the authors' version) or 2.x
   (:func:`~anomsynth.diffusion.ddpm_checkpoints.load_ddpm_pytorch_checkpoint`), also as the presets
   ``authors-rugd:PATH`` and ``authors-rellis:PATH``.

:func:`load_model` picks the right loader from a spec string.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import torch
from torch import nn

from anomsynth.devices import resolve_device
from anomsynth.diffusion.ddpm_checkpoints import (
    V1_TYPE,
    DDPMPytorchSettings,
    load_ddpm_pytorch_checkpoint,
    load_state,
    split_preset,
)
from anomsynth.diffusion.denoiser import Denoiser
from anomsynth.diffusion.noise_schedule import NoiseSchedule
from anomsynth.errors import AnomsynthError

ASSETS_DIR = Path(__file__).resolve().parents[2] / "assets"
DEFAULT_MODEL_DIR = ASSETS_DIR / "default-model"
CONFIG_NAME, WEIGHTS_NAME = "model.json", "model.safetensors"


# --- networks -------------------------------------------------------------------------------


class DiffusersUNet(nn.Module):
    """Adapter: diffusers ``UNet2DModel`` -> plain ``(x, t) -> tensor``."""

    def __init__(self, unet: nn.Module):
        super().__init__()
        self.unet = unet

    def forward(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return self.unet(x, t).sample


def build_network(network_spec: dict) -> tuple[nn.Module, nn.Module]:
    """Network from the ``network`` entry of a model.json -> (callable network, module whose
    state dict is stored)."""
    kind = network_spec.get("type")
    if kind == "diffusers.UNet2DModel":
        from diffusers import UNet2DModel

        unet = UNet2DModel.from_config(network_spec["config"])
        return DiffusersUNet(unet), unet
    if kind == "denoising_diffusion_pytorch.Unet":
        from denoising_diffusion_pytorch import Unet

        unet = Unet(**network_spec["kwargs"])
        return unet, unet
    if kind == V1_TYPE:
        from anomsynth.diffusion.ddpm_v1_unet import UnetV1

        unet = UnetV1(**network_spec["kwargs"])
        return unet, unet
    if kind == "analytic.GaussianOptimalDenoiser":
        from anomsynth.diffusion.analytic import GaussianOptimalDenoiser

        network = GaussianOptimalDenoiser.from_spec(network_spec)
        return network, network
    raise AnomsynthError(f"unknown network type {kind!r} in model config")


def stored_module(network: nn.Module) -> nn.Module:
    """The module whose state dict our format stores (unwraps adapters)."""
    return network.unet if isinstance(network, DiffusersUNet) else network


# --- the project's own format -----------------------------------------------------------------


def save_model(denoiser: Denoiser, directory: str | Path, extra: dict | None = None) -> Path:
    """Write ``model.json`` + ``model.safetensors`` (never pickle) into ``directory``."""
    from safetensors.torch import save_file

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    if not denoiser.spec:
        raise AnomsynthError("this denoiser has no network spec, so it cannot be saved in anomsynth's format")
    config = {
        "format": "anomsynth-denoiser",
        "version": 1,
        "network": denoiser.spec,
        "prediction": denoiser.prediction,
        "schedule": denoiser.schedule.to_config(),
        "image_size": list(denoiser.image_size) if denoiser.image_size else None,
        "clip_x0": denoiser.clip_x0,
        "description": denoiser.description,
        **(extra or {}),
    }
    state = {k: v.detach().cpu().contiguous() for k, v in stored_module(denoiser.network).state_dict().items()}
    save_file(state, str(directory / WEIGHTS_NAME))
    (directory / CONFIG_NAME).write_text(json.dumps(config, indent=2) + "\n")
    return directory


def load_own_model(path: str | Path, device: str | torch.device = "cpu") -> Denoiser:
    """Load our format from a directory holding model.json + model.safetensors (or either file)."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    directory = path if path.is_dir() else path.parent
    config_path, weights_path = directory / CONFIG_NAME, directory / WEIGHTS_NAME
    if not config_path.is_file() or not weights_path.is_file():
        raise AnomsynthError(f"{directory} must hold {CONFIG_NAME} and {WEIGHTS_NAME}")
    try:
        config = json.loads(config_path.read_text())
    except json.JSONDecodeError as error:
        raise AnomsynthError(f"{config_path} is not valid JSON ({error})") from None
    if config.get("format") != "anomsynth-denoiser":
        raise AnomsynthError(f"{config_path} is not an anomsynth model config (no format: anomsynth-denoiser)")
    network, module = build_network(config["network"])
    try:
        state = load_file(str(weights_path))
    except (SafetensorError, OSError) as error:
        raise AnomsynthError(f"{weights_path} is not a readable safetensors file ({error})") from None
    load_state(module, state, weights_path)
    denoiser = Denoiser(
        network,
        NoiseSchedule.from_config(config["schedule"]),
        prediction=config["prediction"],
        image_size=config.get("image_size"),
        clip_x0=config.get("clip_x0", True),
        spec=config["network"],
        description=config.get("description", ""),
    )
    return denoiser.to(device).eval().requires_grad_(False)


# --- diffusers --------------------------------------------------------------------------------

DIFFUSERS_PREDICTIONS = {"epsilon": "epsilon", "v_prediction": "v", "sample": "x0"}


def schedule_from_diffusers(scheduler_config: dict) -> tuple[NoiseSchedule, str, bool]:
    """A diffusers scheduler config -> (schedule, prediction, clip_x0), read by diffusers itself."""
    from diffusers import DDPMScheduler

    scheduler = DDPMScheduler.from_config(scheduler_config)
    prediction = DIFFUSERS_PREDICTIONS.get(scheduler.config.prediction_type)
    if prediction is None:
        raise AnomsynthError(f"unsupported diffusers prediction_type {scheduler.config.prediction_type!r}")
    schedule = NoiseSchedule(scheduler.betas.double(), name="diffusers")
    return schedule, prediction, bool(scheduler.config.clip_sample)


def load_diffusers_model(path: str | Path, device: str | torch.device = "cpu") -> Denoiser:
    """A diffusers pipeline folder (``unet/`` + ``scheduler/``) or a bare UNet2DModel folder.

    A hub id is downloaded when online (honours HF_HUB_OFFLINE). Without a scheduler config the
    diffusers DDPM default (linear, 1000 steps, epsilon) is assumed, with a warning.
    """
    from diffusers import UNet2DModel

    path = Path(path)
    if not path.exists():
        path = _download_hub_repo(str(path))
    unet_dir = path / "unet" if (path / "unet" / "config.json").is_file() else path
    if not (unet_dir / "config.json").is_file():
        raise AnomsynthError(f"{path} is not a diffusers model folder (no config.json or unet/config.json)")
    try:
        unet = UNet2DModel.from_pretrained(str(unet_dir))
    except (OSError, ValueError) as error:
        raise AnomsynthError(f"could not load a UNet2DModel from {unet_dir}: {str(error).splitlines()[0]}") from None
    scheduler_config = None
    for candidate in (path / "scheduler" / "scheduler_config.json", path / "scheduler_config.json"):
        if candidate.is_file():
            scheduler_config = json.loads(candidate.read_text())
            break
    if scheduler_config is None:
        warnings.warn(f"{path} has no scheduler config; assuming diffusers' DDPM defaults", stacklevel=2)
        scheduler_config = {}
    schedule, prediction, clip_x0 = schedule_from_diffusers(scheduler_config)
    size = unet.config.sample_size
    image_size = (size, size) if isinstance(size, int) else tuple(size)
    spec = {"type": "diffusers.UNet2DModel", "config": dict(unet.config)}
    denoiser = Denoiser(DiffusersUNet(unet), schedule, prediction, image_size, clip_x0, spec,
                        f"diffusers model {path.name}")
    return denoiser.to(device).eval().requires_grad_(False)


def _download_hub_repo(repo_id: str) -> Path:
    import os

    if repo_id.count("/") != 1 or os.environ.get("HF_HUB_OFFLINE", "0") not in ("0", "", "false", "False"):
        raise AnomsynthError(
            f"model {repo_id!r} is not a local path, and hub downloads are off (HF_HUB_OFFLINE) or "
            "the name is not a hub id; pass a local folder or 'default'"
        )
    try:
        from huggingface_hub import snapshot_download

        return Path(snapshot_download(repo_id, allow_patterns=["*.json", "*.safetensors", "*.bin"]))
    except Exception as error:  # network failures come in many types
        raise AnomsynthError(f"could not download {repo_id!r} from the hub: {str(error).splitlines()[0]}") from None


# --- one entry point ----------------------------------------------------------------------------


def load_model(
    spec: str | Path | None = "default",
    device: str | torch.device = "cpu",
    ddpm_settings: DDPMPytorchSettings | None = None,
) -> Denoiser:
    """Load a denoiser from a spec.

    ``default`` (or None): the built-in model in assets/; a folder with model.json (or the file
    itself): our format; a folder with a diffusers UNet2DModel; a ``.pt``/``.pth``/``.ckpt`` file:
    a denoising-diffusion-pytorch 1.x or 2.x Trainer checkpoint (architecture from ``ddpm_settings``);
    ``authors-rugd:PATH`` / ``authors-rellis:PATH``: such a checkpoint at the authors' architecture
    (:data:`AUTHORS_PRESETS`; ``ddpm_settings`` is ignored); ``owner/name`` not on disk: a diffusers
    hub repo (when online). ``device``: a torch device or its name, ``auto`` (:mod:`anomsynth.devices`).
    """
    device = resolve_device(device)
    if spec is None or str(spec) == "default":
        if not (DEFAULT_MODEL_DIR / CONFIG_NAME).is_file():
            raise AnomsynthError(f"the built-in model is missing: expected {DEFAULT_MODEL_DIR / CONFIG_NAME}")
        return load_own_model(DEFAULT_MODEL_DIR, device)
    preset = split_preset(str(spec))
    if preset is not None:
        return load_ddpm_pytorch_checkpoint(preset[1], preset[0], device)
    path = Path(spec)
    if path.suffix in (".pt", ".pth", ".ckpt"):
        return load_ddpm_pytorch_checkpoint(path, ddpm_settings, device)
    if path.name in (CONFIG_NAME, WEIGHTS_NAME) or (path.is_dir() and (path / CONFIG_NAME).is_file()):
        return load_own_model(path, device)
    if path.is_file():
        raise AnomsynthError(f"{path} is not a model: expected a model folder, model.json or a .pt checkpoint")
    return load_diffusers_model(path, device)
