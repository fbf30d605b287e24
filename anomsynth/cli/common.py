"""Arguments shared by several commands: the model, the edit settings, the analysis settings, the device."""

from __future__ import annotations

import argparse
import dataclasses
from contextlib import contextmanager
from pathlib import Path

import torch
from tqdm.auto import tqdm

from anomsynth.analysis.analyzer_config import COMPARE_AT, NULLS, SEGMENTERS, AnalyzerConfig
from anomsynth.analysis.fusion import FUSION_RULES
from anomsynth.analysis.results import SAMPLE_RULES
from anomsynth.analysis.segments import SAM_KINDS, SamSettings
from anomsynth.analysis.upsample import UPSAMPLERS
from anomsynth.diffusion.edit import EditConfig
from anomsynth.diffusion.edit_config import EDIT_PRESETS, PRESET_NOTES
from anomsynth.diffusion.guidance import GUIDANCE_MODES
from anomsynth.diffusion.loaders import DDPMPytorchSettings, load_model
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import parse_size


def add_model_args(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("model")
    group.add_argument(
        "--model",
        default="default",
        help="'default' (built-in), a model folder (anomsynth or diffusers), a denoising-diffusion-pytorch "
        "model-N.pt, or a hub id when online",
    )
    group.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:1, ...")
    group.add_argument("--autocast", action="store_true", help="bfloat16 autocast of the network on CUDA")
    group.add_argument("--ddpm-dim", type=int, default=64, help="denoising-diffusion-pytorch Unet dim (authors: 64)")
    group.add_argument("--ddpm-dim-mults", default="1,2,4,8", help="Unet dim_mults (authors: 1,2,4,8)")
    group.add_argument("--ddpm-objective", default="pred_v", choices=["pred_v", "pred_noise", "pred_x0"])
    group.add_argument("--ddpm-schedule", default="sigmoid", choices=["sigmoid", "cosine", "linear"])
    group.add_argument("--ddpm-timesteps", type=int, default=1000)
    group.add_argument("--ddpm-image-size", default="176x216",
                       help="HxW the checkpoint was trained at (default: the authors' RUGD size)")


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
        raise AnomsynthError(
            f"--ddpm-dim-mults must be comma-separated integers, got {args.ddpm_dim_mults!r}"
        ) from None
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
                           choices=(choices or {}).get(f.name, f.metadata["choices"]), help=f.metadata["help"],
                           action=_Given)


class _Given(argparse.Action):
    """Store the value and note that it was given (a --preset fills only the settings not given)."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, values)
        namespace.given_settings = set(getattr(namespace, "given_settings", ())) | {self.dest}


def settings_from_args(args: argparse.Namespace, names=None) -> dict:
    """The EditConfig field values (or those in ``names``) parsed by :func:`add_settings_args`."""
    return {f.name: getattr(args, f.name) for f in dataclasses.fields(EditConfig) if names is None or f.name in names}


def add_edit_args(parser: argparse.ArgumentParser, preset: bool = True) -> None:
    """The EditConfig options, and (for the commands that make maps) --preset."""
    add_settings_args(parser, "synthesis", choices={"guidance": IMAGE_GUIDANCE_MODES})
    if preset:
        parser.add_argument("--preset", choices=tuple(EDIT_PRESETS), default="default",
                            help=preset_help())


def preset_help() -> str:
    points = "; ".join(f"{name} ({note})" for name, note in PRESET_NOTES.items())
    return f"a named speed/quality point: {points}. Options given explicitly override the preset"


def edit_config_from_args(args: argparse.Namespace, given=()) -> EditConfig:
    """The EditConfig of the parsed options: the --preset's settings, except those given explicitly
    (on the command line, or by name in ``given``)."""
    name = getattr(args, "preset", "default")
    explicit = set(getattr(args, "given_settings", ())) | set(given)
    config = EditConfig.preset(name, **{k: v for k, v in settings_from_args(args).items()
                                        if k in explicit or k not in EDIT_PRESETS[name]})
    config.validate()
    return config


DEFAULTS = AnalyzerConfig()


def add_analysis_args(p: argparse.ArgumentParser) -> None:
    """Options of the analysis half (shared with ``detect``); defaults are AnalyzerConfig's."""
    g = p.add_argument_group("analysis")
    g.add_argument("--features", default=DEFAULTS.features,
                   help="feature space: fused (default: the --fusion spaces, calibrated and combined), or one of "
                        "lab, texture, unet, rgb, ssim, maskclip, clip, dinov2, dino, vit, resnet")
    g.add_argument("--fusion", default=",".join(DEFAULTS.fusion), help="spaces fused by --features fused")
    g.add_argument("--fusion-rule", choices=FUSION_RULES, default=DEFAULTS.fusion_rule)
    g.add_argument(
        "--calibration",
        default=None,
        metavar="FILE",
        help="null statistics per space (default: calibration.json beside the model; else each image by itself)",
    )
    g.add_argument("--null", choices=NULLS, default=DEFAULTS.null,
                   help="content: subtract the score expected of ID content like each pixel's (the calibration's "
                        "content null, where it has one); global: the calibration's median")
    g.add_argument("--compare-at", choices=COMPARE_AT, default=DEFAULTS.compare_at,
                   help="edit: compare both images at the edit's resolution; input: the edit upscaled to the input")
    g.add_argument("--weights", help="weights for the feature network (for unet: a model spec, default the built-in)")
    g.add_argument(
        "--upsample",
        choices=UPSAMPLERS,
        default=DEFAULTS.upsample,
        help="bilateral: parameter-free joint bilateral filter; jbu: FeatUp's learned JBU (--jbu-checkpoint)",
    )
    g.add_argument("--jbu-checkpoint", help="FeatUp JBU-stack state dict (needed by --upsample jbu)")
    g.add_argument("--upsample-rank", type=int, default=None,
                   help="upsample only the top-R feature directions (approximate; ~C/R x faster JBU)")
    g.add_argument("--segments", choices=SEGMENTERS, default="superpixel")
    g.add_argument("--sam-checkpoint", help="SAM checkpoint file (for --segments sam)")
    g.add_argument("--sam-kind", choices=SAM_KINDS, default="vit_b")
    g.add_argument("--sam-points", type=int, default=16, help="SAM points per side (default 16)")
    g.add_argument("--superpixels", type=int, default=None, help="number of superpixels (default: by image size)")
    g.add_argument("--superpixel-scales", default=",".join(f"{x:g}" for x in DEFAULTS.superpixel_scales),
                   help="the map is the mean of the segment means of superpixels at these multiples of --superpixels "
                        "(1: one segmentation)")
    g.add_argument("--superpixel-compactness", type=float, default=DEFAULTS.superpixel_compactness,
                   help="SLIC compactness: lower makes superpixels follow colour edges, higher makes them square")
    g.add_argument("--min-segment-area", type=int, default=None, help="drop smaller segments (default: by image size)")
    g.add_argument("--sample-rule", choices=tuple(SAMPLE_RULES), default=DEFAULTS.sample_rule,
                   help="how the raw maps of several edits (--samples) combine: mean; median; trimmed (without the "
                        "lowest and highest); min (changed in every edit); lcb (mean - std over the edits)")
    g.add_argument("--embedding", choices=("tsne", "pca", "none"), default="tsne")


def superpixel_scales(text: str) -> tuple[float, ...]:
    """``"0.5,1,2,4"`` -> ``(0.5, 1.0, 2.0, 4.0)``; one clear error otherwise."""
    try:
        scales = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise AnomsynthError(f"--superpixel-scales takes numbers joined by commas, got {text!r}") from None
    if not scales:
        raise AnomsynthError("--superpixel-scales needs at least one number")
    return scales


def analyzer_config_from_args(args: argparse.Namespace, device: str) -> AnalyzerConfig:
    fusion = tuple(name.strip() for name in args.fusion.split(",") if name.strip())
    return AnalyzerConfig(
        features=args.features,
        fusion=fusion,
        fusion_rule=args.fusion_rule,
        calibration=args.calibration,
        null=args.null,
        compare_at=args.compare_at,
        weights=args.weights,
        upsample=args.upsample,
        jbu_checkpoint=args.jbu_checkpoint,
        segments=args.segments,
        sam_checkpoint=args.sam_checkpoint,
        sam_kind=args.sam_kind,
        sam_settings=SamSettings(points_per_side=args.sam_points),
        superpixels=args.superpixels,
        superpixel_scales=superpixel_scales(args.superpixel_scales),
        superpixel_compactness=args.superpixel_compactness,
        sample_rule=args.sample_rule,
        min_segment_area=args.min_segment_area,
        upsample_rank=args.upsample_rank,
        embedding=args.embedding,
        device=device,
    )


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
    from anomsynth.pipeline import Detector, DetectorConfig

    denoiser = model_from_args(args)
    edit = edit_config_from_args(argparse.Namespace(**{**vars(args), **edit_overrides}), given=edit_overrides)
    config = DetectorConfig(model=args.model, edit=edit, analysis=analyzer_config_from_args(args, str(denoiser.device)),
                            device=str(denoiser.device))
    return Detector(config, denoiser=denoiser)
