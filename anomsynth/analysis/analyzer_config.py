"""The analysis settings: :class:`AnalyzerConfig`, each field declared once (help, choices, bounds,
option name; :mod:`anomsynth.settings`), checked on creation (one clear
:class:`~anomsynth.errors.AnomsynthError` per bad value) and saved / read as JSON."""

from __future__ import annotations

import os
from dataclasses import dataclass

from anomsynth import settings
from anomsynth.analysis.fusion import FUSION_RULES
from anomsynth.analysis.results import SAMPLE_RULES
from anomsynth.analysis.segments import SAM_KINDS, SamArch, SamSettings
from anomsynth.analysis.upsample import UPSAMPLERS
from anomsynth.errors import AnomsynthError
from anomsynth.settings import format_list, parse_list, setting

SEGMENTERS = ("sam", "superpixel", "none")
NULLS = ("content", "content-spread", "global")
COMPARE_AT = ("edit", "input")
EMBEDDINGS = ("tsne", "pca", "none")
FUSED = "fused"
FEATURE_NAMES = "lab, texture, unet, rgb, ssim, maskclip, clip, dinov2, dino, vit, resnet"


def parse_sam_kind(value) -> str | SamArch:
    """A SAM kind's name, or a custom architecture (its fields as a JSON object)."""
    return SamArch(**{k: tuple(v) if isinstance(v, list) else v for k, v in value.items()}) \
        if isinstance(value, dict) else value if isinstance(value, SamArch) else str(value)


@dataclass
class AnalyzerConfig(settings.JsonSettings):
    """Settings of the analysis. ``features`` is a registry name (see ``available_features()``) or
    ``"fused"``: the spaces in ``fusion``, each calibrated (``calibration``: a file, else each image
    by itself), combined by ``fusion_rule``. Defaults chosen on validation scenes
    (docs/experiments/analysis-defaults.md)."""

    features: str = setting(FUSED, "feature space: fused (default: the --fusion spaces, calibrated and combined), "
                                   f"or one of {FEATURE_NAMES}")
    fusion: tuple[str, ...] = setting(("lab", "texture", "rgbdiff"), "spaces fused by --features fused",
                                      parse=parse_list(str), format=format_list)
    fusion_rule: str = setting("mean", "how the calibrated spaces combine", choices=FUSION_RULES)
    calibration: str | None = setting(None, "null statistics per space (default: calibration.json beside the "
                                            "model; else each image by itself)", parse=str, metavar="FILE")
    null: str = setting("content", "content: subtract the score expected of ID content like each pixel's (the "
                                   "calibration's content null, where it has one); global: the calibration's median; "
                                   "content-spread: also scale by the spread of the pixel's neighbours", choices=NULLS)
    compare_at: str = setting("edit", "edit: compare both images at the edit's resolution; input: the edit upscaled "
                                      "to the input", choices=COMPARE_AT)
    weights: str | None = setting(None, "weights for the feature network (for unet: a model spec, default the "
                                        "built-in)", parse=str)
    upsample: str = setting("bilateral", "bilateral: parameter-free joint bilateral filter; jbu: FeatUp's learned "
                                         "JBU (--jbu-checkpoint)", choices=UPSAMPLERS)
    jbu_checkpoint: str | None = setting(None, "FeatUp JBU-stack state dict (needed by --upsample jbu)", parse=str)
    upsample_rank: int | None = setting(None, "upsample only the top-R feature directions (approximate; ~C/R x "
                                              "faster JBU)", parse=int, min=1)
    segments: str = setting("superpixel", "segments whose mean the map is", choices=SEGMENTERS)
    sam_checkpoint: str | None = setting(None, "SAM checkpoint file (for --segments sam)", parse=str)
    sam_kind: str | SamArch = setting("vit_b", "SAM architecture", parse=parse_sam_kind, choices=SAM_KINDS)
    sam_settings: SamSettings = setting(help="SAM's automatic-mask settings", default_factory=SamSettings,
                                        parse=lambda v: v if isinstance(v, SamSettings) else SamSettings(**v),
                                        cli=None)
    superpixels: int | None = setting(None, "number of superpixels (default: by image size, about one per 120 "
                                            "pixels, 24 to 300)", parse=int, min=1)
    superpixel_scales: tuple[float, ...] = setting(
        (0.5, 1.0, 2.0, 4.0), "the map is the mean of the segment means of superpixels at these multiples of "
                              "--superpixels (1: one segmentation)",
        parse=parse_list(float), format=format_list, min=0.0, min_open=True, max=64.0)
    superpixel_compactness: float = setting(10.0, "SLIC compactness: lower makes superpixels follow colour edges, "
                                                  "higher makes them square", min=0.0, min_open=True, max=1000.0)
    min_segment_area: int | None = setting(None, "drop smaller segments, in pixels; their pixels keep raw scores "
                                                 "(default: by image size, H*W / 2500, at least 4)", parse=int, min=0)
    sample_rule: str = setting("mean", "how the raw maps of several edits (--samples) combine: mean; median; "
                                       "trimmed (without the lowest and highest); min (changed in every edit); "
                                       "lcb (mean - std over the edits)", choices=tuple(SAMPLE_RULES))
    embedding: str = setting("tsne", "the joint picture of both images' features", choices=EMBEDDINGS)
    channel_chunk: int = setting(64, "feature channels scored at a time (memory)", min=1, cli=None)
    device: str = setting("auto", "where the feature networks run: auto (the first CUDA GPU when there is one, "
                                  "else the CPU), cpu, cuda, cuda:1", cli=None)

    _what = "analysis setting"

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Every check that needs no model or file, each a one-line AnomsynthError (run on creation;
        the learned JBU's weights are checked by the Analyzer, which may be given them)."""
        for f in settings.declared(type(self)):
            value = getattr(self, f.name)
            if isinstance(value, os.PathLike) and f.metadata.get("kind") is str:
                setattr(self, f.name, os.fspath(value))  # a file path given as a Path: saved as text
            if not (f.name == "sam_kind" and isinstance(value, SamArch)):  # a custom architecture: no choices
                settings.check_value(f.name, f.metadata, getattr(self, f.name))
        if self.features == FUSED and (not self.fusion or FUSED in self.fusion):
            raise AnomsynthError("fused features need a list of feature spaces (e.g. lab,texture,unet)")
