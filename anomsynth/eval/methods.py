"""The methods of Table I by name: how each one turns an image into an anomaly map.

A :class:`Method` is data. Detector methods (ours, guidance baselines, analysis ablations, SSIM)
are an :class:`~anomsynth.diffusion.edit.EditConfig` and an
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
import json
import re
from dataclasses import dataclass, field

from anomsynth.analysis.analyzer_config import AnalyzerConfig
from anomsynth.diffusion.edit import EditConfig
from anomsynth.diffusion.edit_config import MAX_SAMPLES
from anomsynth.errors import AnomsynthError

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


BUILTIN: dict[str, Method] = {
    m.name: m
    for m in (
        _m("ssim", "SSIM (input vs. edit)", "baseline", "SSIM", analysis={"features": "ssim", "segments": "none"}),
        _m(
            "gmm", "GMM (20 comp.) w/ U-Net features + superpixels", "baseline", "GMM w/ MaskCLIP + SAM", baseline="gmm"
        ),
        _m(
            "nn",
            "Nearest neighbour (50k) w/ U-Net features + superpixels",
            "baseline",
            "Nearest neighbour w/ MaskCLIP + SAM",
            baseline="nn",
        ),
        _m(
            "flow",
            "Normalizing flow (GMM base) w/ U-Net features + superpixels",
            "baseline",
            "Normalizing flow w/ MaskCLIP + SAM",
            baseline="flow",
        ),
        _m(
            "gmm-maskclip",
            "GMM w/ MaskCLIP + superpixels",
            "baseline",
            "GMM w/ MaskCLIP + SAM",
            baseline="gmm",
            baseline_options={"features": "maskclip"},
        ),
        _m(
            "nn-maskclip",
            "Nearest neighbour w/ MaskCLIP + superpixels",
            "baseline",
            "Nearest neighbour w/ MaskCLIP + SAM",
            baseline="nn",
            baseline_options={"features": "maskclip"},
        ),
        _m(
            "flow-maskclip",
            "Normalizing flow w/ MaskCLIP + superpixels",
            "baseline",
            "Normalizing flow w/ MaskCLIP + SAM",
            baseline="flow",
            baseline_options={"features": "maskclip"},
        ),
        _m(
            "mismatched",
            "Guidance w/o timestep matching",
            "guidance",
            "Guidance w/o timestep matching",
            edit={"guidance": "mismatched"},
        ),
        _m(
            "forward",
            "Forward timestep matching",
            "guidance",
            "Forward timestep matching",
            edit={"guidance": "forward"},
        ),
        _m(
            "reverse-approx",
            "Reverse matching, gradient w.r.t. mu0 only",
            "guidance",
            None,
            edit={"guidance": "reverse-approx"},
        ),
        _m("rgb", "Ours w/ RGB features (cosine)", "ablation", "Ours w/ RGB", analysis={"features": "rgb"}),
        _m(
            "rgbdiff",
            "Plain RGB difference of the same edit + superpixels",
            "ablation",
            "Ours w/ RGB",
            analysis={"features": "rgbdiff"},
        ),
        _m("lab", "Ours w/ CIELAB only", "ablation", None, analysis={"features": "lab"}),
        _m("texture", "Ours w/ texture only", "ablation", None, analysis={"features": "texture"}),
        _m(
            "unet",
            "Ours w/ U-Net features only (the earlier default)",
            "ablation",
            "Ours w/ FeatUp",
            analysis={"features": "unet"},
        ),
        _m("no-segments", "Ours w/o segments", "ablation", "Ours w/o SAM", analysis={"segments": "none"}),
        _m(
            "bilinear",
            "Ours w/ bilinear instead of the bilateral upsampler",
            "ablation",
            "Ours w/o FeatUp",
            analysis={"upsample": "bilinear"},
        ),
        _m("resnet", "Ours w/ ResNet", "ablation", "Ours w/ ResNet", analysis={"features": "resnet"}),
        _m("dinov2", "Ours w/ DINOv2", "ablation", "Ours w/ DINOv2", analysis={"features": "dinov2"}),
        _m("vit", "Ours w/ ViT", "ablation", "Ours w/ ViT", analysis={"features": "vit"}),
        _m("clip", "Ours w/ CLIP", "ablation", "Ours w/ CLIP", analysis={"features": "clip"}),
        _m("dino", "Ours w/ DINOv1", "ablation", "Ours w/ DINOv1", analysis={"features": "dino"}),
        _m(
            "maskclip",
            "Ours w/ MaskCLIP (paper's features)",
            "ours",
            "Ours w/ FeatUp",
            analysis={"features": "maskclip"},
        ),
        _m(
            "oracle",
            "Ours given the clean twin as its edit (an oracle: a perfect edit; world datasets only)",
            "oracle",
            edit_source="twin",
        ),
        _m(
            "ours",
            "Ours (reverse matching; CIELAB + texture + RGB diff., content-null calibrated; superpixels at 4 scales)",
            "ours",
            "Ours w/ FeatUp",
        ),
    )
}

DEFAULT_METHODS = ("ssim", "gmm", "nn", "flow", "mismatched", "forward", "rgb", "rgbdiff", "lab", "texture", "unet",
                   "no-segments", "ours")
NEEDS_WEIGHTS = {"maskclip", "clip", "dinov2", "dino", "vit", "resnet"}


def split_names(text: str) -> list[str]:
    """Split ``"a,b[x=1,y=2],c"`` at commas outside brackets."""
    names, depth, current = [], 0, ""
    for ch in text:
        depth += ch == "["
        depth -= ch == "]"
        if ch == "," and depth == 0:
            names.append(current.strip())
            current = ""
        else:
            current += ch
    if depth != 0:
        raise AnomsynthError(f"unbalanced brackets in methods {text!r}")
    names.append(current.strip())
    return [n for n in names if n]


def _parse_value(key: str, text: str, target):
    kind = None
    for f in dataclasses.fields(target) if target else ():
        if f.name == key:
            kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
    if text.lower() == "none" and (kind is None or "None" in kind):
        return None
    if kind and kind.startswith("tuple["):  # several values joined by "+" (commas separate overrides)
        parts = [p.strip() for p in text.split("+") if p.strip()]
        if kind.startswith("tuple[float"):
            try:
                return tuple(float(p) for p in parts)
            except ValueError:
                raise AnomsynthError(f"{key} takes numbers joined by '+', got {text!r}") from None
        return tuple(parts)
    for caster in ((int,) if kind and kind.startswith("int") else ()) + (
        (float,) if kind and ("float" in kind or "int" in kind) else ()
    ):
        try:
            return caster(text)
        except ValueError:
            pass
    if kind is None:  # estimator parameter: number if it looks like one
        for caster in (int, float):
            try:
                return caster(text)
            except ValueError:
                pass
    return text


def resolve(name: str) -> Method:
    """``"ours"`` or ``"ours[features=rgb,segments=none]"`` -> :class:`Method`."""
    match = re.fullmatch(r"\s*([A-Za-z0-9_-]+)\s*(?:\[(.*)\])?\s*", name)
    if not match:
        raise AnomsynthError(f"cannot read method {name!r}; write NAME or NAME[key=value,...]")
    base_name, overrides = match.group(1), match.group(2)
    if base_name not in BUILTIN:
        raise AnomsynthError(f"unknown method {base_name!r}; choose one of {', '.join(BUILTIN)}")
    base = BUILTIN[base_name]
    if not overrides:
        return base
    edit, analysis, options = dict(base.edit), dict(base.analysis), dict(base.baseline_options)
    instruments = {"anytime": base.anytime}
    pairs = {}
    for part in split_names(overrides):
        if "=" not in part:
            raise AnomsynthError(f"method override {part!r} in {name!r} is not key=value")
        key, value = (s.strip() for s in part.split("=", 1))
        key = key.replace("-", "_")
        if base.is_oracle and (key in EDIT_KEYS or key in INSTRUMENT_KEYS or key == "samples"):
            raise AnomsynthError(f"{base_name!r} makes no edit (its edit is the clean twin): {key!r} does not apply")
        if key in INSTRUMENT_KEYS and not base.is_baseline:
            instruments[key] = _parse_instrument(key, value, name)
        elif key == "samples" and not base.is_baseline:
            edit[key] = _parse_samples(value, name)
        elif base.is_baseline:
            options[key] = _parse_value(key, value, AnalyzerConfig if key in BASELINE_KEYS else None)
        elif key in EDIT_KEYS:
            edit[key] = _parse_value(key, value, EditConfig)
        elif key in ANALYSIS_KEYS:
            analysis[key] = _parse_value(key, value, AnalyzerConfig)
        else:
            raise AnomsynthError(
                f"unknown setting {key!r} for method {base_name!r}; use an EditConfig or AnalyzerConfig field"
            )
        pairs[key] = value
    canonical = f"{base_name}[{','.join(f'{k}={v}' for k, v in sorted(pairs.items()))}]"
    label = f"{base.label} [{', '.join(f'{k}={v}' for k, v in sorted(pairs.items()))}]"
    return Method(canonical, label, base.group, base.paper_row, edit=edit, analysis=analysis,
                  baseline=base.baseline, baseline_options=options, edit_source=base.edit_source, **instruments)


def _parse_samples(value: str, name: str) -> int:
    """``samples=N`` -> N in 1..MAX_SAMPLES."""
    try:
        n = int(value)
    except ValueError:
        n = 0
    if not 1 <= n <= MAX_SAMPLES:
        raise AnomsynthError(f"samples={value!r} in method {name!r}: write a whole number from 1 to {MAX_SAMPLES}")
    return n


def _parse_instrument(key: str, value: str, name: str):
    """``anytime=k/K`` -> (k, K) with 1 <= k <= K."""
    try:
        k, total = (int(v) for v in value.split("/"))
        if 1 <= k <= total:
            return (k, total)
    except ValueError:
        pass
    raise AnomsynthError(f"{key}={value!r} in method {name!r}: write k/K with 1 <= k <= K")


def with_instruments(methods: list[Method], samples: int = 0, anytime: int = 0, target: str = "ours") -> list[Method]:
    """``methods`` plus ``target[samples=N]`` (``eval --samples N``, N >= 1; 0: none) and
    ``target[anytime=k/K]`` for k = 1..K-1 (``eval --anytime K``; k = K is ``target`` itself)."""
    if not 0 <= samples <= MAX_SAMPLES or anytime < 0:
        raise AnomsynthError(f"--samples must be in 0..{MAX_SAMPLES} and --anytime >= 0, got {samples} and {anytime}")
    extra = ([f"{target}[samples={samples}]"] if samples else []) + \
        [f"{target}[anytime={k}/{anytime}]" for k in range(1, anytime)]
    if extra and target not in {m.name for m in methods}:
        methods = methods + [resolve(target)]
    names = {m.name for m in methods}
    return methods + [m for m in map(resolve, extra) if m.name not in names]


def resolve_all(text: str | list[str] | None) -> list[Method]:
    names = list(DEFAULT_METHODS) if not text else (split_names(text) if isinstance(text, str) else list(text))
    methods = [resolve(n) for n in names]
    seen = set()
    unique = [m for m in methods if not (m.name in seen or seen.add(m.name))]
    return unique


def config_key(config) -> str:
    """A short stable hash of a dataclass config (what an edit / analysis depends on)."""
    data = dataclasses.asdict(config)
    return hashlib.sha1(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()[:12]


__all__ = ["Method", "BUILTIN", "DEFAULT_METHODS", "PAPER", "resolve", "resolve_all", "split_names", "config_key",
           "with_instruments"]
