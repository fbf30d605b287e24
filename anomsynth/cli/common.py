"""Arguments shared by several commands: the model, the edit settings, the analysis settings, the device."""

from __future__ import annotations

import argparse
from contextlib import contextmanager
from pathlib import Path

from tqdm.auto import tqdm

from anomsynth import settings
from anomsynth.analysis.analyzer_config import AnalyzerConfig
from anomsynth.devices import AUTO, DEVICE_HELP, resolve_device
from anomsynth.diffusion.ddpm_checkpoints import DDPMPytorchSettings
from anomsynth.diffusion.edit_config import EDIT_PRESETS, IMAGE_GUIDANCE_MODES, PRESET_NOTES, EditConfig
from anomsynth.diffusion.loaders import load_model
from anomsynth.errors import AnomsynthError


def add_device_arg(parser) -> None:
    """``--device``, the same default (``auto``) in every command."""
    parser.add_argument("--device", default=AUTO, help=DEVICE_HELP)


def add_model_args(parser: argparse.ArgumentParser) -> None:
    """``--model``, ``--device``, ``--autocast`` and the ``--ddpm-*`` options of
    :class:`DDPMPytorchSettings` (declared there)."""
    group = parser.add_argument_group("model")
    group.add_argument(
        "--model",
        default="default",
        help="'default' (built-in), a model folder (anomsynth or diffusers), a denoising-diffusion-pytorch "
        "model-N.pt, or a hub id when online",
    )
    add_device_arg(group)
    group.add_argument("--autocast", action="store_true", help="bfloat16 autocast of the network on CUDA")
    settings.add_options(group, DDPMPytorchSettings)


def model_from_args(args: argparse.Namespace):
    ddpm = DDPMPytorchSettings(**settings.option_values(DDPMPytorchSettings, args))
    denoiser = load_model(args.model, resolve_device(args.device), ddpm)
    denoiser.autocast = bool(args.autocast)
    return denoiser


def add_settings_args(parser: argparse.ArgumentParser, title: str, names=None, choices: dict | None = None) -> None:
    """One option per EditConfig field (or those in ``names``): its default, help, choices and
    bounds come from the field; ``choices`` narrows them per field."""
    settings.add_options(parser.add_argument_group(title), EditConfig, names, choices, action=_Given)


class _Given(argparse.Action):
    """Store the value and note that it was given (a --preset fills only the settings not given)."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, values)
        namespace.given_settings = set(getattr(namespace, "given_settings", ())) | {self.dest}


def settings_from_args(args: argparse.Namespace, names=None) -> dict:
    """The EditConfig field values (or those in ``names``) parsed by :func:`add_settings_args`."""
    return settings.option_values(EditConfig, args, names)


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
    return EditConfig.preset(name, **{k: v for k, v in settings_from_args(args).items()
                                      if k in explicit or k not in EDIT_PRESETS[name]})


def add_analysis_args(p: argparse.ArgumentParser) -> None:
    """Options of the analysis half (shared with ``detect``): one per AnalyzerConfig field that
    declares one, its default, help, choices and bounds from the field."""
    settings.add_options(p.add_argument_group("analysis"), AnalyzerConfig)


def analyzer_config_from_args(args: argparse.Namespace, device: str) -> AnalyzerConfig:
    """The AnalyzerConfig of the options of :func:`add_analysis_args`, on ``device``."""
    return AnalyzerConfig(**settings.option_values(AnalyzerConfig, args), device=device)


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
