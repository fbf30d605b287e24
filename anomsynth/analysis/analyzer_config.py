"""The analysis settings: :class:`AnalyzerConfig`, which checks itself on creation (one clear
:class:`~anomsynth.errors.AnomsynthError` per bad value), and the names of its choices."""

from __future__ import annotations

from dataclasses import dataclass, field

from anomsynth.analysis.fusion import FUSION_RULES
from anomsynth.analysis.results import SAMPLE_RULES
from anomsynth.analysis.segments import SamArch, SamSettings
from anomsynth.analysis.upsample import UPSAMPLERS
from anomsynth.errors import AnomsynthError

SEGMENTERS = ("sam", "superpixel", "none")
NULLS = ("content", "content-spread", "global")
COMPARE_AT = ("edit", "input")
FUSED = "fused"


@dataclass
class AnalyzerConfig:
    """Settings of the analysis. ``features`` is a registry name (see ``available_features()``) or
    ``"fused"``: the spaces in ``fusion``, each calibrated (``calibration``: a file, else each image
    by itself), combined by ``fusion_rule``."""

    features: str = FUSED
    # chosen on validation scenes (docs/experiments/analysis-defaults.md)
    fusion: tuple[str, ...] = ("lab", "texture", "rgbdiff")
    fusion_rule: str = "mean"
    calibration: str | None = None  # calibration JSON (see fusion.py)
    null: str = "content"  # "content": the calibration's content null where it has one; "global": its medians;
    # "content-spread": the content null's expectation, and its neighbours' spread scaling the null's scale
    compare_at: str = "edit"  # "edit": both images at the edit's resolution; "input": the edit upscaled
    weights: str | None = None  # local weights file for the feature network
    upsample: str = "bilateral"  # "bilateral" (parameter-free) | "bilinear" | "jbu" (FeatUp weights)
    jbu_checkpoint: str | None = None  # FeatUp JBU-stack state dict (needed by "jbu")
    segments: str = "superpixel"  # "sam" | "superpixel" | "none"
    sam_checkpoint: str | None = None
    sam_kind: str | SamArch = "vit_b"
    sam_settings: SamSettings = field(default_factory=SamSettings)
    superpixels: int | None = None  # None: about one per 120 pixels, 24 to 300 (see superpixel_count)
    superpixel_scales: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)  # the map is the mean of the segment
    # means of superpixels at these multiples of ``superpixels`` (chosen on validation scenes,
    # docs/experiments/analysis-defaults.md)
    superpixel_compactness: float = 10.0  # SLIC's colour / space trade-off (lower: segments follow colour edges)
    min_segment_area: int | None = None  # pixels; smaller segments are dropped (their pixels keep raw
    # scores); None: H*W / 2500, at least 4
    sample_rule: str = "mean"  # how the raw maps of several edits combine (SAMPLE_RULES)
    embedding: str = "tsne"  # "tsne" | "pca" | "none"
    channel_chunk: int = 64
    upsample_rank: int | None = None  # keep the top-r feature directions before upsampling (faster JBU)
    device: str = "cpu"

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Every check that needs no model or file, each a one-line AnomsynthError (run on creation;
        the learned JBU's weights are checked by the Analyzer, which may be given them)."""
        if self.segments not in SEGMENTERS:
            raise AnomsynthError(f"unknown segments {self.segments!r}; choose one of {', '.join(SEGMENTERS)}")
        if self.upsample not in UPSAMPLERS:
            raise AnomsynthError(f"unknown upsample {self.upsample!r}; choose one of {', '.join(UPSAMPLERS)}")
        if self.compare_at not in COMPARE_AT:
            raise AnomsynthError(f"compare_at must be one of {', '.join(COMPARE_AT)}, got {self.compare_at!r}")
        if self.null not in NULLS:
            raise AnomsynthError(f"null must be one of {', '.join(NULLS)}, got {self.null!r}")
        if not 0 < self.superpixel_compactness <= 1000:
            raise AnomsynthError(f"superpixel_compactness must be in (0, 1000], got {self.superpixel_compactness!r}")
        if not self.superpixel_scales or any(not (0 < float(x) <= 64) for x in self.superpixel_scales):
            raise AnomsynthError(f"superpixel_scales must be one or more numbers in (0, 64], "
                                 f"got {self.superpixel_scales!r}")
        if self.sample_rule not in SAMPLE_RULES:
            raise AnomsynthError(f"unknown sample rule {self.sample_rule!r}; choose one of {', '.join(SAMPLE_RULES)}")
        if self.fusion_rule not in FUSION_RULES:
            raise AnomsynthError(f"unknown fusion rule {self.fusion_rule!r}; choose one of {', '.join(FUSION_RULES)}")
        if self.features == FUSED and (not self.fusion or FUSED in self.fusion):
            raise AnomsynthError("fused features need a list of feature spaces (e.g. lab,texture,unet)")
