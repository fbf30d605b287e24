"""The app's settings, by name, derived from the library's configs; input checks; the CLI command.

The controls of the page are named after the fields of :class:`EditConfig` (every declared one:
:data:`EDIT_FIELDS`) and of the analysis (:data:`ANALYSIS_FIELDS`); :data:`SETTING_NAMES` is both,
the order of the settings among the page's inputs. A control's range and choices come from its
field's declaration (:func:`control_range`, :func:`control_choices`; :mod:`anomsynth.settings`);
the page's units differ from the library's in three derived ways (:func:`to_library`,
:func:`to_page`): the strength is shown as log10 (its slider spans the declared typical range,
1e2..1e6 -> 2..6), an optional number's None is 0 on the page (``steps``, ``t_start``,
``robust_scale``), ``segments`` is a checkbox (superpixel or none). Values arrive as a
``{name: value}`` dict; :func:`detector_config` turns them into the library's
:class:`DetectorConfig`, whose configs check every value on creation. A field the engine adds to
``EditConfig`` later appears here by itself.
"""

from __future__ import annotations

import base64
import dataclasses
import math
import re
import shlex
from pathlib import Path
from typing import Any

import numpy as np
import torch

from anomsynth import settings as declarations
from anomsynth.analysis.analyzer_config import AnalyzerConfig
from anomsynth.diffusion.ddpm_checkpoints import DDPMPytorchSettings
from anomsynth.diffusion.edit_config import IMAGE_GUIDANCE_MODES, EditConfig
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import limit_side, load_image
from anomsynth.pipeline import DetectorConfig, default_analysis

MAX_SIDE = 512  # larger inputs are downscaled (keeping the aspect) before the edit and the analysis
EDIT_FIELDS = tuple(f.name for f in declarations.declared(EditConfig))
ANALYSIS_FIELDS = ("features", "upsample", "segments", "embedding")  # the analysis settings the page offers
SETTING_NAMES = EDIT_FIELDS + ANALYSIS_FIELDS
LOG_SCALE = ("strength",)  # shown as log10 on the page
PAGE_CHOICES = {  # where the page offers fewer choices than the library
    "guidance": IMAGE_GUIDANCE_MODES,  # ideal needs the analytic model
    "upsample": ("bilateral", "bilinear"),  # jbu needs FeatUp's checkpoint
}
OFFLINE_FEATURES = ("fused", "lab", "texture", "unet", "rgb", "rgbdiff", "ssim")
ONLINE_FEATURES = ("maskclip", "clip", "dino", "dinov2", "vit", "resnet")


def _field(name: str) -> dataclasses.Field:
    for cls in (EditConfig, AnalyzerConfig):
        if name in {f.name for f in dataclasses.fields(cls)}:
            return declarations.field_of(cls, name)
    raise AnomsynthError(f"unknown setting {name!r}")


def declaration(name: str) -> dict:
    """The declaration (field metadata) of a page setting: EditConfig's field, else AnalyzerConfig's."""
    return dict(_field(name).metadata)


def _number(value, name: str) -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise AnomsynthError(f"{name} must be a number, got {value!r}") from None
    if not np.isfinite(number):
        raise AnomsynthError(f"{name} must be a finite number, got {value!r}")
    return number


def _whole(number: float, name: str, value) -> int:
    if number != int(number):
        raise AnomsynthError(f"{name} must be a whole number, got {value!r}")
    return int(number)


def _from_log10(value, name: str, meta: dict) -> float:
    """A log10 page value -> the library's, rounded to what the page shows (4 decimals: 3.4771 ->
    3e3, not 2999.99); above log10 of the declared maximum is refused naming the page's unit."""
    number = _number(value, f"log10 {name}")
    if meta.get("max") is not None and number > math.log10(meta["max"]):
        raise AnomsynthError(f"log10 {name} must be at most {math.log10(meta['max']):g}, got {value!r}")
    library = 10.0 ** number
    rounded = float(f"{library:.3g}")
    return rounded if rounded > 0 and abs(math.log10(rounded) - number) < 5e-5 else library


def to_library(name: str, value):
    """A page value -> the library's, by the field's declaration (the library checks its bounds)."""
    if name == "segments":
        return "superpixel" if value else "none"  # a checkbox on the page
    meta = declaration(name)
    kind = meta.get("kind")
    if name in LOG_SCALE:
        return _from_log10(value, name, meta)
    if kind not in (int, float):
        return value if kind is None else kind(value)
    if value is None or value == "" or (meta.get("optional") and not value):  # an empty box; 0 for an optional
        return None if meta.get("optional") else declarations.default_of(_field(name))
    number = _number(value, name)
    return _whole(number, name, value) if kind is int else number


def to_page(name: str, value):
    """A library value -> the page's (for the controls' values)."""
    if name == "segments":
        return value != "none"
    if name in LOG_SCALE:
        return round(math.log10(value), 4)
    if value is None and declaration(name).get("kind") in (int, float):
        return 0
    return value


def control_range(name: str) -> dict[str, float]:
    """``{"minimum": ..., "maximum": ...}`` of a page control in the page's units: the declared
    typical range where there is one (a slider's ends), else the declared bounds; 0 for an
    optional number (its None)."""
    meta = declaration(name)
    low, high = meta.get("typical") or (meta.get("min"), meta.get("max"))
    out = {}
    if low is not None:
        out["minimum"] = 0 if meta.get("optional") and meta.get("kind") in (int, float) else to_page(name, low)
    if high is not None:
        out["maximum"] = to_page(name, high)
    return out


def model_choices(name: str) -> list:
    """The choices of a model control: :class:`DDPMPytorchSettings`' declared ones (``objective``,
    ``beta_schedule``)."""
    return list(declarations.field_of(DDPMPytorchSettings, name).metadata["choices"])


def control_choices(name: str) -> list:
    """The choices a page control offers: the declared ones, narrowed by :data:`PAGE_CHOICES`."""
    declared = declaration(name).get("choices") or ()
    narrowed = PAGE_CHOICES.get(name)
    return [c for c in declared if narrowed is None or c in narrowed]


def default_values() -> dict[str, Any]:
    """``{name: page value}`` of every edit and analysis setting: the library's defaults."""
    edit, analysis = EditConfig(), default_analysis()
    values = {name: getattr(edit, name) for name in EDIT_FIELDS}
    values.update({name: getattr(analysis, name) for name in ANALYSIS_FIELDS})
    return {name: to_page(name, value) for name, value in values.items()}


def preset_values(name: str) -> tuple[int, int]:
    """The page's (samples, steps) of an edit preset (:meth:`EditConfig.preset`)."""
    edit = EditConfig.preset(name)
    return edit.samples, to_page("steps", edit.steps)


def settings(**overrides) -> dict[str, Any]:
    """The defaults with some values changed by name (unknown names are refused)."""
    values = default_values()
    unknown = set(overrides) - set(values)
    if unknown:
        raise AnomsynthError(f"unknown settings: {', '.join(sorted(unknown))}")
    values.update(overrides)
    return values


def detector_config(values: dict[str, Any], model: str = "default", device: str = "auto") -> DetectorConfig:
    """``{name: page value}`` -> the library's config (values checked here or by the library)."""
    edit = EditConfig(**{name: to_library(name, values[name]) for name in EDIT_FIELDS if name in values})
    changes = {name: to_library(name, values[name]) for name in ANALYSIS_FIELDS if name in values}
    analysis = dataclasses.replace(default_analysis(), device=device, **changes)
    return DetectorConfig(model=model, edit=edit, analysis=analysis, device=device)


def library_settings(config: DetectorConfig) -> dict[str, Any]:
    """A run's settings in the library's units, the values :func:`command_line` passes
    (``strength`` 3000.0, not the slider's log10 3.4771; ``t_start`` None for pure noise)."""
    values = dataclasses.asdict(config.edit)
    values.update({name: getattr(config.analysis, name) for name in ANALYSIS_FIELDS})
    return values


def analysis_cli_args(analysis: AnalyzerConfig) -> list[str]:
    """The options of the page's analysis settings (:data:`ANALYSIS_FIELDS`)."""
    return declarations.command_args(analysis, ANALYSIS_FIELDS)


def command_line(config: DetectorConfig, image: str = "INPUT.png", out: str = "OUT", model_args=(),
                 max_side: int | None = MAX_SIDE) -> str:
    """The equivalent ``python -m anomsynth detect ...`` command of one run (``--max-side``: the
    app's downscale of large uploads, :func:`prepare_input`)."""
    args = ["python", "-m", "anomsynth", "detect", image, "-o", out, *model_args,
            *config.edit.cli_args(), *analysis_cli_args(config.analysis),
            *(["--max-side", str(max_side)] if max_side is not None else [])]
    return shlex.join(args)


# --- input ---------------------------------------------------------------------------------------


def _decode_data_url(url: str) -> bytes:
    try:
        return base64.b64decode(url.split(",", 1)[1])
    except (IndexError, ValueError):
        raise AnomsynthError("the uploaded image data could not be decoded") from None


def prepare_input(value: Any, max_side: int = MAX_SIDE) -> tuple[torch.Tensor, list[str]]:
    """An upload (Gradio file payload dict, path, bytes, PIL image or array) -> ``(3, H, W)`` in
    [0, 1] and notes for the user. Images whose long side exceeds ``max_side`` are downscaled."""
    if value is None or (isinstance(value, dict) and not (value.get("path") or value.get("url"))):
        raise AnomsynthError("upload an image first (or pick an example)")
    if isinstance(value, dict):
        path, url = value.get("path"), value.get("url") or ""
        source = path if path else (_decode_data_url(url) if url.startswith("data:") else None)
        if source is None:
            raise AnomsynthError("the upload did not arrive; try again")
        name = value.get("orig_name") or (Path(path).name if path else "image")
    else:
        source, name = value, (Path(value).name if isinstance(value, (str, Path)) else "image")
    try:
        image = load_image(source)
    except AnomsynthError as error:
        message = str(error)
        if isinstance(source, (str, Path)):
            message = message.replace(str(source), name)
        raise AnomsynthError(message) from None
    notes = conversion_notes(source, name)
    h, w = image.shape[-2:]
    image = limit_side(image, max_side)  # the same function as detect --max-side
    if tuple(image.shape[-2:]) != (h, w):
        notes.append(f"{name} is {w}x{h}; downscaled to {image.shape[-1]}x{image.shape[-2]} for the edit and "
                     "the analysis")
    return image, notes


def conversion_notes(source, name: str) -> list[str]:
    """What :func:`~anomsynth.imageio.load_image` did to turn ``source`` into RGB, one note per
    conversion (grayscale, palette, alpha composited onto white, 16-bit, CMYK); [] for RGB."""
    from PIL import Image

    try:
        if isinstance(source, Image.Image):
            image = source
        elif isinstance(source, (str, Path, bytes)):
            import io

            image = Image.open(io.BytesIO(source) if isinstance(source, bytes) else source)
        else:
            return []
    except Exception:  # the loader has read it already; a note is not worth an error
        return []
    try:
        return _mode_notes(image, name)
    finally:
        if image is not source:
            image.close()


def _mode_notes(image, name: str) -> list[str]:
    mode, notes = image.mode, []
    if mode in ("L", "LA", "1"):
        notes.append(f"{name} is {'black and white (1-bit)' if mode == '1' else 'grayscale'}; "
                     "its gray is used for R, G and B")
    elif mode in ("I;16", "I;16B", "I;16L", "I;16N", "I"):
        notes.append(f"{name} is 16-bit grayscale; scaled to 0..1 and its gray used for R, G and B")
    elif mode == "F":
        notes.append(f"{name} is floating-point grayscale; scaled to 0..1 and its gray used for R, G and B")
    elif mode in ("P", "PA"):
        notes.append(f"{name} is a palette image; its colours converted to RGB")
    elif mode == "CMYK":
        notes.append(f"{name} is CMYK; converted to RGB")
    alpha = mode in ("RGBA", "LA", "PA") or (mode == "P" and "transparency" in image.info)
    if alpha:
        try:
            low = image.convert("RGBA").getchannel("A").getextrema()[0]
        except Exception:
            low = 0
        if low < 255:
            notes.append(f"{name} has transparent pixels; composited onto white (what the model sees there)")
    return notes


# --- feature spaces -----------------------------------------------------------------------------


def feature_availability() -> dict[str, str | None]:
    """``{feature space: None if it can run here, else the reason}``. Offline (HF_HUB_OFFLINE=1),
    the networks whose weights are not cached cannot run; online they download on first use."""
    from anomsynth.analysis.features import hub_offline
    from anomsynth.analysis.registry import load_features

    reasons: dict[str, str | None] = {name: None for name in OFFLINE_FEATURES + ONLINE_FEATURES}
    if not hub_offline():
        return reasons
    for name in ONLINE_FEATURES:
        try:
            load_features(name, device="cpu")
        except AnomsynthError:
            reasons[name] = "no weights on this machine (offline)"
        except Exception as error:  # a broken install must not stop the app from starting
            reasons[name] = f"cannot load ({type(error).__name__})"
    return reasons


_SERVER_PATH = re.compile(r"(?:[A-Za-z]:)?(?:[\\/][^\s'\"\\/:,;()]+){2,}[\\/]?")


def hide_paths(message: str) -> str:
    """``message`` with every file path of the server cut to its last part (``…/name``): a page
    never tells a visitor where the server keeps its files."""
    return _SERVER_PATH.sub(lambda m: "…/" + re.split(r"[\\/]", m.group(0).rstrip("/\\"))[-1], message)


def page_message(error: Exception) -> str:
    """The library's one-line message, with command-line advice replaced by advice for the page
    and server paths hidden (:func:`hide_paths`)."""
    message = hide_paths(str(error))
    if "offline" in message and "no weights for features" in message:
        name = message.split("'")[1] if "'" in message else "this"
        return (f"the {name} feature space needs network weights that are not on this machine (it runs offline); "
                f"choose {', '.join(OFFLINE_FEATURES[:-1])} or {OFFLINE_FEATURES[-1]}")
    for cli, page in (("--segments sam needs --sam-checkpoint FILE (or use --segments superpixel)",
                       "SAM segments need a SAM checkpoint; use superpixel segments"),
                      ("pass --weights FILE", "give the weights file")):
        message = message.replace(cli, page)
    return message
