"""denoising-diffusion-pytorch checkpoints, 1.x (the authors') and 2.x, and the authors' presets.

A Trainer checkpoint ``model-N.pt`` is ``{'step', 'model', 'opt', 'ema', 'scaler', 'version'}``:
``model`` is the GaussianDiffusion state (the Unet under ``model.*`` plus the schedule buffers
``betas``, ``alphas_cumprod``, ..., ``loss_weight``), ``ema`` the ema-pytorch state (the same
under ``ema_model.*``). A bare GaussianDiffusion state dict (``model.*`` + buffers) loads too.

The library version is read from the Unet's tensors: 1.x blocks normalise with GroupNorm
(``block1.norm.weight``; our :class:`~anomsynth.diffusion.ddpm_v1_unet.UnetV1`), 2.x blocks with
RMSNorm (``block1.norm.g``; the installed denoising-diffusion-pytorch). The schedule comes from
the stored ``betas`` and the objective from the stored ``loss_weight`` where they say it; what a
checkpoint does not record (dim, dim_mults, image size) comes from :class:`DDPMPytorchSettings`
or a preset of :data:`AUTHORS_PRESETS`.
"""

from __future__ import annotations

import pickle
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from anomsynth import settings
from anomsynth.diffusion.denoiser import Denoiser
from anomsynth.diffusion.noise_schedule import NoiseSchedule
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import parse_size
from anomsynth.settings import format_list, parse_list, setting

DDPM_PYTORCH_OBJECTIVES = {"pred_noise": "epsilon", "pred_v": "v", "pred_x0": "x0"}
V1_TYPE, V2_TYPE = "anomsynth.UnetV1", "denoising_diffusion_pytorch.Unet"


def parse_image_size(value) -> tuple[int, int]:
    """``"176x216"`` or ``[176, 216]`` -> ``(176, 216)``."""
    if isinstance(value, str):
        return parse_size(value)
    h, w = (int(v) for v in value)
    return h, w


@dataclass
class DDPMPytorchSettings(settings.JsonSettings):
    """What a denoising-diffusion-pytorch checkpoint does not record. Defaults: the authors'
    architecture (dim 64, mults 1,2,4,8, pred_v, sigmoid, T = 1000) at their RUGD size, 176x216.
    Each field declared once (:mod:`anomsynth.settings`): its ``--ddpm-*`` option and the app's
    model controls come from it; checked on creation."""

    dim: int = setting(64, "denoising-diffusion-pytorch Unet dim (authors: 64)", min=1, cli="--ddpm-dim")
    dim_mults: tuple[int, ...] = setting((1, 2, 4, 8), "Unet dim_mults (authors: 1,2,4,8)", parse=parse_list(int),
                                         format=format_list, min=1, cli="--ddpm-dim-mults")
    objective: str = setting("pred_v", "what the network predicts (authors: pred_v)",
                             choices=("pred_v", "pred_noise", "pred_x0"),
                             cli="--ddpm-objective")
    beta_schedule: str = setting("sigmoid", "noise schedule (authors: sigmoid)",
                                 choices=("sigmoid", "cosine", "linear"), cli="--ddpm-schedule")
    timesteps: int = setting(1000, "diffusion timesteps T (authors: 1000)", min=1, cli="--ddpm-timesteps")
    image_size: tuple[int, int] = setting((176, 216), "HxW the checkpoint was trained at (default: the authors' "
                                                      "RUGD size)", parse=parse_image_size,
                                          format=lambda size: "x".join(map(str, size)), min=1,
                                          cli="--ddpm-image-size")
    use_ema: bool = setting(True, "use the checkpoint's EMA weights", cli=None)
    unet_kwargs: dict = setting(help="further Unet arguments", default_factory=dict, cli=None)
    name: str = setting("", "a preset's name, for messages", cli=None)

    _what = "model setting"

    def __post_init__(self):
        settings.settle(self)


# The authors' training scripts (siddancha/anomalies-by-diffusion-synthesis, diffunc/train/):
# rugd_full_id_train.py and rellis_full_id_train.py, Unet(dim=64, dim_mults=(1, 2, 4, 8)),
# GaussianDiffusion(image_size=(H, W), timesteps=1000) with the library defaults pred_v, sigmoid.
AUTHORS_PRESETS = {
    "authors-rugd": DDPMPytorchSettings(image_size=(176, 216), name="the authors' RUGD model"),
    "authors-rellis": DDPMPytorchSettings(image_size=(152, 240), name="the authors' RELLIS-3D model"),
}


def split_preset(spec: str) -> tuple[DDPMPytorchSettings, Path] | None:
    """``authors-rugd:PATH`` -> (preset settings, PATH); None when ``spec`` names no preset."""
    name, colon, path = str(spec).partition(":")
    if name not in AUTHORS_PRESETS:
        if name.startswith("authors-") and not Path(str(spec)).exists():
            raise AnomsynthError(f"unknown preset {name!r}; choose one of {', '.join(AUTHORS_PRESETS)} (as NAME:PATH)")
        return None
    if not colon or not path:
        raise AnomsynthError(f"preset {name} needs the checkpoint's path: --model {name}:PATH/model-10.pt")
    return AUTHORS_PRESETS[name], Path(path)


def load_state(module: nn.Module, state: dict, source) -> None:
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


def prefixed(state: dict, prefix: str) -> dict:
    return {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}


def diffusion_state(data: dict, use_ema: bool, path: Path) -> tuple[dict, str]:
    """The GaussianDiffusion state of a Trainer checkpoint (EMA or online) or a bare state dict
    -> (state, which: 'EMA' / 'online' / 'bare')."""
    if use_ema and isinstance(data.get("ema"), dict):
        return prefixed(data["ema"], "ema_model."), "EMA"
    if isinstance(data.get("model"), dict):
        if use_ema:
            warnings.warn(f"{path} has no EMA weights; using the online model", stacklevel=3)
        return data["model"], "online"
    if any(k.startswith("model.") for k in data):
        return data, "bare"
    raise AnomsynthError(f"{path} is not a denoising-diffusion-pytorch Trainer checkpoint (no 'ema' or 'model' "
                         f"entry, no 'model.*' tensors; found {len(data)} entries, e.g. {', '.join(list(data)[:3])})")


def unet_generation(state: dict, source) -> str:
    """'1.x' (GroupNorm blocks) or '2.x' (RMSNorm blocks) from a Unet state dict's names."""
    norms = [k for k in state if ".block1.norm." in k]
    if any(k.endswith(".norm.weight") for k in norms):
        return "1.x"
    if any(k.endswith(".norm.g") for k in norms):
        return "2.x"
    raise AnomsynthError(
        f"{source}: neither denoising-diffusion-pytorch 1.11 (GroupNorm, block1.norm.weight) nor 2.x (RMSNorm, "
        f"block1.norm.g): found {len(state)} tensors, e.g. {', '.join(list(state)[:3])}")


def build_unet(generation: str, kwargs: dict) -> tuple[nn.Module, dict]:
    """The Unet of a library generation -> (module, spec for model.json)."""
    if generation == "1.x":
        from anomsynth.diffusion.ddpm_v1_unet import UnetV1

        return UnetV1(**kwargs), {"type": V1_TYPE, "kwargs": kwargs}
    from denoising_diffusion_pytorch import Unet

    return Unet(**kwargs), {"type": V2_TYPE, "kwargs": kwargs}


def objective_from_loss_weight(state: dict, alpha_bar: torch.Tensor) -> str | None:
    """The objective whose ``loss_weight`` buffer (snr-based, with or without min-SNR 5) this is."""
    stored = state.get("loss_weight")
    if stored is None or stored.shape != alpha_bar.shape:
        return None
    snr = alpha_bar / (1 - alpha_bar)
    for clipped in (snr, snr.clamp(max=5.0)):
        candidates = {"pred_noise": clipped / snr, "pred_x0": clipped, "pred_v": clipped / (snr + 1)}
        for name, weight in candidates.items():
            if torch.allclose(stored.double(), weight, rtol=1e-3, atol=1e-6):
                return name
    return None


def schedule_from_state(state: dict, settings: DDPMPytorchSettings, path: Path) -> NoiseSchedule:
    """The stated schedule, or the stored ``betas`` (with a warning) where they differ."""
    schedule = NoiseSchedule.named(settings.beta_schedule, settings.timesteps)
    stored = state.get("betas")
    if stored is not None:
        stored = stored.double()
        if stored.shape != schedule.betas.shape or not torch.allclose(stored, schedule.betas, atol=1e-6):
            warnings.warn(f"{path}: stored betas ({stored.numel()} steps) differ from the stated "
                          f"{settings.beta_schedule} schedule with {settings.timesteps} steps; using the stored ones",
                          stacklevel=3)
            schedule = NoiseSchedule(stored, name="checkpoint")
    return schedule


def load_ddpm_pytorch_checkpoint(
    path: str | Path, settings: DDPMPytorchSettings | None = None, device: str | torch.device = "cpu"
) -> Denoiser:
    """A denoising-diffusion-pytorch 1.x or 2.x checkpoint -> Denoiser (EMA weights by default)."""
    settings = settings or DDPMPytorchSettings()
    path = Path(path)
    if settings.objective not in DDPM_PYTORCH_OBJECTIVES:
        raise AnomsynthError(f"unknown objective {settings.objective!r}; "
                             f"choose one of {', '.join(DDPM_PYTORCH_OBJECTIVES)}")
    data = read_torch_checkpoint(path)
    state, which = diffusion_state(data, settings.use_ema, path)
    unet_state = prefixed(state, "model.")
    if not unet_state:
        raise AnomsynthError(f"{path} holds no Unet weights (no 'model.*' tensors)")
    generation = unet_generation(unet_state, path)
    kwargs = {"dim": settings.dim, "dim_mults": list(settings.dim_mults), **settings.unet_kwargs}
    unet, spec = build_unet(generation, kwargs)
    load_state(unet, unet_state, f"{path} (denoising-diffusion-pytorch {generation} Unet, stated dim={settings.dim}, "
                                 f"dim_mults={tuple(settings.dim_mults)})")
    schedule = schedule_from_state(state, settings, path)
    objective = objective_from_loss_weight(state, schedule.alpha_bar) or settings.objective
    if objective != settings.objective:
        warnings.warn(f"{path}: its loss_weight buffer is that of {objective}, not the stated {settings.objective}; "
                      f"using {objective}", stacklevel=2)
    what = settings.name or "denoising-diffusion-pytorch checkpoint"
    description = (f"{what}: {path.name}, denoising-diffusion-pytorch {generation}, step {data.get('step', '?')}, "
                   f"{which} weights, {objective}, {settings.image_size[0]}x{settings.image_size[1]}")
    denoiser = Denoiser(unet, schedule, DDPM_PYTORCH_OBJECTIVES[objective], tuple(settings.image_size), True, spec,
                        description)
    return denoiser.to(device).eval().requires_grad_(False)

