"""The methods of Table I by name: how each one turns an image into an anomaly map.

A :class:`Method` is data. Detector methods (ours, guidance baselines, analysis ablations, SSIM)
are an :class:`~anomsynth.diffusion.edit_config.EditConfig` and an
:class:`~anomsynth.analysis.analyzer_config.AnalyzerConfig`, both given as overrides of the run's base
settings (the base is "ours": reverse timestep matching, the fused CIELAB + texture + RGB-difference
analysis, superpixels at 4 scales);
methods whose edit settings agree share one edit per image and seed, methods whose analysis
differs only in ``segments`` share the raw score. Baseline methods (GMM, nearest neighbour,
flow) are an estimator of :mod:`anomsynth.eval.baselines` on a feature space, "+ segments".
``oracle`` is the base analysis given a perfect edit, the world's clean twin of each frame: the
ceiling of the analysis, not a method one can run on an unlabelled image.

Names may carry overrides: ``ours[features=rgb,segments=none]``, ``forward[strength=2e4]``,
``gmm[features=maskclip,pca=64]``. Keys are EditConfig / AnalyzerConfig fields for detector
methods (``samples=N``: the mean map of N seeds, sample 0 = the method's own seed), the
instrument ``anytime=k/K`` (the map after the k-th of K evenly spaced reverse steps, from
mu0(x_t); k = K is the final map), and for baselines ``features``, ``segments``,
``superpixels``, ``min_segment_area`` or estimator parameters. Offline, the paper's MaskCLIP is
replaced by the diffusion model's own ``unet`` features and SAM by superpixels; the ``maskclip``-based
rows run when its weights are
available (cached or passed with ``weights=FILE``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import re
from dataclasses import dataclass, field

from anomsynth.analysis.analyzer_config import AnalyzerConfig
from anomsynth.diffusion.edit_config import EditConfig

# Table I of the paper: (RUGD AUC-PR, RUGD F1*, RELLIS AUC-PR, RELLIS F1*)
PAPER = {
    "SSIM": (0.293, 0.410, 0.278, 0.506),
    "GMM w/ MaskCLIP + SAM": (0.554, 0.587, 0.549, 0.534),
    "Nearest neighbour w/ MaskCLIP + SAM": (0.705, 0.629, 0.536, 0.498),
    "Normalizing flow w/ MaskCLIP + SAM": (0.616, 0.596, 0.541, 0.545),
    "Guidance w/o timestep matching": (0.629, 0.591, 0.462, 0.522),
    "Forward timestep matching": (0.697, 0.578, 0.462, 0.514),
    "Ours w/ ResNet": (0.424, 0.524, 0.255, 0.484),
    "Ours w/o SAM": (0.645, 0.737, 0.396, 0.546),
    "Ours w/ RGB": (0.302, 0.591, 0.144, 0.482),
    "Ours w/ DINOv2": (0.685, 0.598, 0.416, 0.518),
    "Ours w/ ViT": (0.692, 0.571, 0.255, 0.493),
    "Ours w/ CLIP": (0.694, 0.585, 0.499, 0.532),
    "Ours w/ DINOv1": (0.665, 0.622, 0.416, 0.521),
    "Ours w/o FeatUp": (0.724, 0.858, 0.475, 0.549),
    "Ours w/ FeatUp": (0.709, 0.599, 0.568, 0.540),
}

GROUPS = ("baseline", "guidance", "ablation", "ours", "oracle")
EDIT_SOURCES = ("model", "twin")  # twin: the world's clean twin stands in for the edit (an oracle)
EDIT_KEYS = {f.name for f in dataclasses.fields(EditConfig)} - {"seed"}
ANALYSIS_KEYS = {f.name for f in dataclasses.fields(AnalyzerConfig)} - {"sam_settings", "device"}
BASELINE_KEYS = {"features", "weights", "segments", "superpixels", "min_segment_area"}
INSTRUMENT_KEYS = {"anytime"}  # samples=N is an edit setting (EditConfig.samples)


@dataclass(frozen=True)
class Method:
    name: str  # canonical, with overrides: "ours[features=rgb]"
    label: str  # row of the table
    group: str  # one of GROUPS
    paper_row: str | None = None  # key of PAPER
    edit: dict = field(default_factory=dict)  # EditConfig overrides (detector methods)
    analysis: dict = field(default_factory=dict)  # AnalyzerConfig overrides (detector methods)
    baseline: str | None = None  # estimator name (baseline methods)
    baseline_options: dict = field(default_factory=dict)  # features, segments, estimator params
    anytime: tuple[int, int] | None = None  # (k, K): the map at the k-th of K evenly spaced steps
    edit_source: str = "model"  # one of EDIT_SOURCES

    def __hash__(self):
        return hash(self.name)

    @property
    def samples(self) -> int | None:
        """The samples this method sets (None: the run's edit setting)."""
        return self.edit.get("samples")

    @property
    def is_oracle(self) -> bool:
        return self.edit_source == "twin"

    @property
    def is_baseline(self) -> bool:
        return self.baseline is not None

    @property
    def paper(self) -> tuple | None:
        return PAPER.get(self.paper_row) if self.paper_row else None

    def edit_config(self, base: EditConfig) -> EditConfig:
        return dataclasses.replace(base, **self.edit)

    def analysis_config(self, base: AnalyzerConfig) -> AnalyzerConfig:
        return dataclasses.replace(base, **self.analysis)

    @property
    def features(self) -> str:
        if self.is_baseline:
            return self.baseline_options.get("features", "unet")
        return self.analysis.get("features", "unet")

    @property
    def folder(self) -> str:
        """A file-system-safe folder name for the method's cached maps."""
        safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", self.name).strip("_")
        if safe == self.name:
            return safe
        return f"{safe}-{hashlib.sha1(self.name.encode()).hexdigest()[:6]}"


def _m(name, label, group, paper_row=None, **kw) -> Method:
    return Method(name, label, group, paper_row, **kw)


BUILTIN: dict[str, Method] = {m.name: m for m in (
    _m("ssim", "SSIM (input vs. edit)", "baseline", "SSIM", analysis={"features": "ssim", "segments": "none"}),
    _m("gmm", "GMM (20 comp.) w/ U-Net features + superpixels", "baseline", "GMM w/ MaskCLIP + SAM", baseline="gmm"),
    _m("nn", "Nearest neighbour (50k) w/ U-Net features + superpixels", "baseline",
       "Nearest neighbour w/ MaskCLIP + SAM", baseline="nn"),
    _m("flow", "Normalizing flow (GMM base) w/ U-Net features + superpixels", "baseline",
       "Normalizing flow w/ MaskCLIP + SAM", baseline="flow"),
    _m("gmm-maskclip", "GMM w/ MaskCLIP + superpixels", "baseline", "GMM w/ MaskCLIP + SAM", baseline="gmm",
       baseline_options={"features": "maskclip"}),
    _m("nn-maskclip", "Nearest neighbour w/ MaskCLIP + superpixels", "baseline",
       "Nearest neighbour w/ MaskCLIP + SAM", baseline="nn", baseline_options={"features": "maskclip"}),
    _m("flow-maskclip", "Normalizing flow w/ MaskCLIP + superpixels", "baseline",
       "Normalizing flow w/ MaskCLIP + SAM", baseline="flow", baseline_options={"features": "maskclip"}),
    _m("mismatched", "Guidance w/o timestep matching", "guidance", "Guidance w/o timestep matching",
       edit={"guidance": "mismatched"}),
    _m("forward", "Forward timestep matching", "guidance", "Forward timestep matching", edit={"guidance": "forward"}),
    _m("reverse-approx", "Reverse matching, gradient w.r.t. mu0 only", "guidance", None,
       edit={"guidance": "reverse-approx"}),
    _m("rgb", "Ours w/ RGB features (cosine)", "ablation", "Ours w/ RGB", analysis={"features": "rgb"}),
    _m("rgbdiff", "Plain RGB difference of the same edit + superpixels", "ablation", "Ours w/ RGB",
       analysis={"features": "rgbdiff"}),
    _m("lab", "Ours w/ CIELAB only", "ablation", None, analysis={"features": "lab"}),
    _m("texture", "Ours w/ texture only", "ablation", None, analysis={"features": "texture"}),
    _m("unet", "Ours w/ U-Net features only (the earlier default)", "ablation", "Ours w/ FeatUp",
       analysis={"features": "unet"}),
    _m("no-segments", "Ours w/o segments", "ablation", "Ours w/o SAM", analysis={"segments": "none"}),
    _m("bilinear", "Ours w/ bilinear instead of the bilateral upsampler", "ablation", "Ours w/o FeatUp",
       analysis={"upsample": "bilinear"}),
    _m("resnet", "Ours w/ ResNet", "ablation", "Ours w/ ResNet", analysis={"features": "resnet"}),
    _m("dinov2", "Ours w/ DINOv2", "ablation", "Ours w/ DINOv2", analysis={"features": "dinov2"}),
    _m("vit", "Ours w/ ViT", "ablation", "Ours w/ ViT", analysis={"features": "vit"}),
    _m("clip", "Ours w/ CLIP", "ablation", "Ours w/ CLIP", analysis={"features": "clip"}),
    _m("dino", "Ours w/ DINOv1", "ablation", "Ours w/ DINOv1", analysis={"features": "dino"}),
    _m("maskclip", "Ours w/ MaskCLIP (paper's features)", "ours", "Ours w/ FeatUp", analysis={"features": "maskclip"}),
    _m("oracle", "Ours given the clean twin as its edit (an oracle: a perfect edit; world datasets only)", "oracle",
       edit_source="twin"),
    _m("ours", "Ours (reverse matching; CIELAB + texture + RGB diff., content-null calibrated; superpixels at 4 "
       "scales)", "ours", "Ours w/ FeatUp"),
)}

DEFAULT_METHODS = ("ssim", "gmm", "nn", "flow", "mismatched", "forward", "rgb", "rgbdiff", "lab", "texture", "unet",
                   "no-segments", "ours")
NEEDS_WEIGHTS = {"maskclip", "clip", "dinov2", "dino", "vit", "resnet"}


__all__ = ["Method", "BUILTIN", "DEFAULT_METHODS", "PAPER", "NEEDS_WEIGHTS"]
