"""Arguments shared by several commands: the model, the edit settings, the device."""

from __future__ import annotations

import argparse
import dataclasses
from contextlib import contextmanager
from pathlib import Path

import torch
from tqdm.auto import tqdm

from anomsynth.diffusion.edit import EditConfig
from anomsynth.diffusion.guidance import GUIDANCE_MODES
from anomsynth.diffusion.loaders import DDPMPytorchSettings, load_model
from anomsynth.errors import AnomsynthError


def parse_size(text: str) -> tuple[int, int]:
    """'HxW' -> (H, W)."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise AnomsynthError(f"size must look like HxW (e.g. 152x240), got {text!r}") from None
    if h < 1 or w < 1:
        raise AnomsynthError(f"size must be positive, got {text!r}")
    return h, w


def add_model_args(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("model")
    group.add_argument("--model", default="default",
                       help="'default' (built-in), a model folder (anomsynth or diffusers), a denoising-diffusion-pytorch "
                            "model-N.pt, or a hub id when online")
    group.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:1, ...")
    group.add_argument("--autocast", action="store_true", help="bfloat16 autocast of the network on CUDA")
    group.add_argument("--ddpm-dim", type=int, default=64, help="denoising-diffusion-pytorch Unet dim (authors: 64)")
    group.add_argument("--ddpm-dim-mults", default="1,2,4,8", help="Unet dim_mults (authors: 1,2,4,8)")
    group.add_argument("--ddpm-objective", default="pred_v", choices=["pred_v", "pred_noise", "pred_x0"])
    group.add_argument("--ddpm-schedule", default="sigmoid", choices=["sigmoid", "cosine", "linear"])
    group.add_argument("--ddpm-timesteps", type=int, default=1000)
    group.add_argument("--ddpm-image-size", default="152x240", help="HxW the checkpoint was trained at")


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise AnomsynthError(f"unknown device {name!r}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise AnomsynthError("CUDA was asked for but no GPU is available; use --device cpu")
    return device


def model_from_args(args: argparse.Namespace):
    try:
        mults = tuple(int(v) for v in args.ddpm_dim_mults.split(","))
    except ValueError:
        raise AnomsynthError(f"--ddpm-dim-mults must be comma-separated integers, got {args.ddpm_dim_mults!r}") from None
    settings = DDPMPytorchSettings(
        dim=args.ddpm_dim, dim_mults=mults, objective=args.ddpm_objective, beta_schedule=args.ddpm_schedule,
        timesteps=args.ddpm_timesteps, image_size=parse_size(args.ddpm_image_size),
    )
    denoiser = load_model(args.model, resolve_device(args.device), settings)
    denoiser.autocast = bool(args.autocast)
    return denoiser


IMAGE_GUIDANCE_MODES = tuple(m for m in GUIDANCE_MODES if m != "ideal")  # ideal: the analytic model only


def add_settings_args(parser: argparse.ArgumentParser, title: str, names=None, choices: dict | None = None) -> None:
    """One option per EditConfig field (or those in ``names``): its default, help and choices
    come from the field; ``choices`` narrows them per field."""
    group = parser.add_argument_group(title)
    for f in dataclasses.fields(EditConfig):
        if names is not None and f.name not in names:
            continue
        group.add_argument(f"--{f.name.replace('_', '-')}", type=f.metadata["parse"], default=f.default,
                           choices=(choices or {}).get(f.name, f.metadata["choices"]), help=f.metadata["help"])


def settings_from_args(args: argparse.Namespace, names=None) -> dict:
    """The EditConfig field values (or those in ``names``) parsed by :func:`add_settings_args`."""
    return {f.name: getattr(args, f.name) for f in dataclasses.fields(EditConfig) if names is None or f.name in names}


def add_edit_args(parser: argparse.ArgumentParser) -> None:
    add_settings_args(parser, "synthesis", choices={"guidance": IMAGE_GUIDANCE_MODES})


def edit_config_from_args(args: argparse.Namespace) -> EditConfig:
    config = EditConfig(**settings_from_args(args))
    config.validate()
    return config


@contextmanager
def step_observer(config: EditConfig, rerun_path: str | None, application: str):
    """A per-step callback for the sampler: a tqdm bar, plus a Rerun recording when asked.

    Yields ``(on_step, recorder)``; the recording (if any) is closed by the caller after it logs
    its final images.
    """
    recorder = None
    if rerun_path:
        from anomsynth.recording import StepRecorder

        recorder = StepRecorder(rerun_path, application=application)
    with tqdm(desc=f"{config.sampler} {config.guidance}", unit="step", dynamic_ncols=True) as bar:
        def on_step(record):
            bar.total = record.total_steps
            bar.update(1)
            bar.set_postfix(t=record.t, grad=f"{float(record.grad_norm.mean()):.3g}")
            if recorder is not None:
                recorder.log_step(record)

        yield on_step, recorder


def output_folder(path: str | Path) -> Path:
    """Create the output folder ``path`` (and its parents); a one-line error when that fails."""
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise AnomsynthError(f"cannot create output folder {out} ({error.strerror})") from None
    return out


def detector_from_args(args: argparse.Namespace, **edit_overrides):
    """A Detector from the shared model / edit / analysis options (``edit_overrides`` replace
    edit options by name, e.g. ``guidance``), on the model those options load."""
    from anomsynth.cli.analyze import analyzer_config_from_args
    from anomsynth.pipeline import Detector, DetectorConfig

    denoiser = model_from_args(args)
    edit = edit_config_from_args(argparse.Namespace(**{**vars(args), **edit_overrides}))
    config = DetectorConfig(model=args.model, edit=edit, analysis=analyzer_config_from_args(args, str(denoiser.device)),
                            device=str(denoiser.device))
    return Detector(config, denoiser=denoiser)
