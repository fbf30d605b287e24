"""Loading and saving denoisers (:class:`~anomsynth.diffusion.denoiser.Denoiser`, re-exported here).

Networks come from three places:

1. the project's own format: ``model.json`` (network type and config, schedule, prediction,
   image size) + ``model.safetensors`` (weights), see :func:`save_model` / :func:`load_own_model`;
2. a diffusers ``UNet2DModel`` directory with its scheduler config (:func:`load_diffusers_model`);
3. a denoising-diffusion-pytorch Trainer checkpoint ``model-N.pt`` (:func:`load_ddpm_pytorch_checkpoint`).

:func:`load_model` picks the right loader from a spec string.
"""

from __future__ import annotations

import json
import pickle
import warnings
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from anomsynth.diffusion.denoiser import PREDICTIONS, Denoiser, Prediction  # noqa: F401 (re-exported)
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
    _load_state(module, state, weights_path)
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


def _load_state(module: nn.Module, state: dict, source) -> None:
    """Strict state-dict load with a one-line error naming the mismatch."""
    try:
        result = module.load_state_dict(state, strict=False)
    except RuntimeError as error:  # shape mismatches
        lines = [line.strip() for line in str(error).splitlines() if "size mismatch" in line]
        raise AnomsynthError(
            f"weights in {source} do not fit the network: {len(lines)} tensors have other shapes "
            f"(first: {lines[0][:160] if lines else str(error)[:160]})"
        ) from None
    problems = [*result.missing_keys[:3], *result.unexpected_keys[:3]]
    if result.missing_keys or result.unexpected_keys:
        raise AnomsynthError(
            f"weights in {source} do not fit the network: {len(result.missing_keys)} missing and "
            f"{len(result.unexpected_keys)} unexpected tensors (e.g. {', '.join(problems)})"
        )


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
    denoiser = Denoiser(DiffusersUNet(unet), schedule, prediction, image_size, clip_x0, spec, f"diffusers model {path.name}")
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


# --- denoising-diffusion-pytorch ----------------------------------------------------------------

DDPM_PYTORCH_OBJECTIVES = {"pred_noise": "epsilon", "pred_v": "v", "pred_x0": "x0"}


@dataclass
class DDPMPytorchSettings:
    """What a denoising-diffusion-pytorch checkpoint does not record; defaults are the authors'."""

    dim: int = 64
    dim_mults: tuple[int, ...] = (1, 2, 4, 8)
    objective: str = "pred_v"
    beta_schedule: str = "sigmoid"
    timesteps: int = 1000
    image_size: tuple[int, int] = (152, 240)
    use_ema: bool = True
    unet_kwargs: dict = field(default_factory=dict)


def read_torch_checkpoint(path: Path) -> dict:
    """torch.load(weights_only=True) with a one-line error for files that are not checkpoints."""
    if not path.is_file():
        raise AnomsynthError(f"no such checkpoint file: {path}")
    try:
        data = torch.load(str(path), map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, zipfile.BadZipFile, RuntimeError, EOFError, ValueError, OSError, IndexError,
            KeyError, TypeError, AttributeError) as error:  # what the unpickler raises on junk varies
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise AnomsynthError(f"{path} is not a loadable PyTorch checkpoint ({first[:200]})") from None
    if not isinstance(data, dict):
        raise AnomsynthError(f"{path} holds a {type(data).__name__}, not a checkpoint dictionary")
    return data


def _prefixed(state: dict, prefix: str) -> dict:
    return {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}


def load_ddpm_pytorch_checkpoint(
    path: str | Path, settings: DDPMPytorchSettings | None = None, device: str | torch.device = "cpu"
) -> Denoiser:
    """A denoising-diffusion-pytorch Trainer checkpoint -> Denoiser (EMA weights by default).

    The Trainer stores ``{'step', 'model', 'opt', 'ema', 'scaler', 'version'}``; the EMA's
    ``ema_model.model.*`` tensors are the Unet. The schedule buffers saved with the model
    (``betas``) are used when present; they must agree with the stated schedule or a warning says so.
    """
    from denoising_diffusion_pytorch import Unet

    settings = settings or DDPMPytorchSettings()
    path = Path(path)
    data = read_torch_checkpoint(path)
    if "ema" not in data and "model" not in data:
        raise AnomsynthError(f"{path} is not a denoising-diffusion-pytorch Trainer checkpoint (no 'ema' or 'model' entry)")
    if settings.objective not in DDPM_PYTORCH_OBJECTIVES:
        raise AnomsynthError(f"unknown objective {settings.objective!r}; choose one of {', '.join(DDPM_PYTORCH_OBJECTIVES)}")
    if settings.use_ema and isinstance(data.get("ema"), dict):
        diffusion_state = _prefixed(data["ema"], "ema_model.")
    else:
        if settings.use_ema:
            warnings.warn(f"{path} has no EMA weights; using the online model", stacklevel=2)
        diffusion_state = data["model"]
    unet_state = _prefixed(diffusion_state, "model.")
    if not unet_state:
        raise AnomsynthError(f"{path} holds no Unet weights (no 'model.*' tensors)")
    kwargs = {"dim": settings.dim, "dim_mults": tuple(settings.dim_mults), **settings.unet_kwargs}
    unet = Unet(**kwargs)
    _load_state(unet, unet_state, f"{path} (stated Unet dim={settings.dim}, dim_mults={tuple(settings.dim_mults)})")
    schedule = NoiseSchedule.named(settings.beta_schedule, settings.timesteps)
    if "betas" in diffusion_state:
        stored = diffusion_state["betas"].double()
        if stored.shape != schedule.betas.shape or not torch.allclose(stored, schedule.betas, atol=1e-6):
            warnings.warn(
                f"{path}: stored betas differ from the stated {settings.beta_schedule} schedule "
                f"with {settings.timesteps} steps; using the stored ones",
                stacklevel=2,
            )
            schedule = NoiseSchedule(stored, name="checkpoint")
    spec = {"type": "denoising_diffusion_pytorch.Unet", "kwargs": {**kwargs, "dim_mults": list(kwargs["dim_mults"])}}
    denoiser = Denoiser(
        unet, schedule, DDPM_PYTORCH_OBJECTIVES[settings.objective], tuple(settings.image_size), True, spec,
        f"denoising-diffusion-pytorch checkpoint {path.name} (step {data.get('step', '?')})",
    )
    return denoiser.to(device).eval().requires_grad_(False)


# --- one entry point ----------------------------------------------------------------------------


def load_model(
    spec: str | Path | None = "default",
    device: str | torch.device = "cpu",
    ddpm_settings: DDPMPytorchSettings | None = None,
) -> Denoiser:
    """Load a denoiser from a spec.

    ``default`` (or None): the built-in model in assets/; a folder with model.json (or the file
    itself): our format; a folder with a diffusers UNet2DModel; a ``.pt``/``.pth``/``.ckpt`` file:
    a denoising-diffusion-pytorch Trainer checkpoint; ``owner/name`` not on disk: a diffusers hub
    repo (when online).
    """
    if spec is None or str(spec) == "default":
        if not (DEFAULT_MODEL_DIR / CONFIG_NAME).is_file():
            raise AnomsynthError(f"the built-in model is missing: expected {DEFAULT_MODEL_DIR / CONFIG_NAME}")
        return load_own_model(DEFAULT_MODEL_DIR, device)
    path = Path(spec)
    if path.suffix in (".pt", ".pth", ".ckpt"):
        return load_ddpm_pytorch_checkpoint(path, ddpm_settings, device)
    if path.name in (CONFIG_NAME, WEIGHTS_NAME) or (path.is_dir() and (path / CONFIG_NAME).is_file()):
        return load_own_model(path, device)
    if path.is_file():
        raise AnomsynthError(f"{path} is not a model: expected a model folder, model.json or a .pt checkpoint")
    return load_diffusers_model(path, device)
