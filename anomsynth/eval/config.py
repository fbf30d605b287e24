"""The settings of one evaluation run (:class:`EvalConfig`) and what cached results depend on."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

from anomsynth.analysis.analyzer_config import AnalyzerConfig
from anomsynth.devices import AUTO
from anomsynth.diffusion.edit_config import EditConfig
from anomsynth.eval.datasets import Source
from anomsynth.eval.metrics import DEFAULT_BINS

RUN_FORMAT = "anomsynth-eval/1"
METRIC_VARIANTS = ("ours", "authors")


def eval_analysis_base() -> AnalyzerConfig:
    """The base analysis of every detector method: the pipeline's defaults, no t-SNE picture."""
    from anomsynth.pipeline import default_analysis

    return dataclasses.replace(default_analysis(), embedding="none")


@dataclass
class EvalConfig:
    """Everything a run depends on. ``edit`` / ``analysis`` are the base ("ours") settings.

    Report-only settings (not part of :meth:`fingerprint`; change them on resume freely):
    ``methods``, ``n``, ``bins``, the size rules, ``metric_variant`` (``ours``: our definitions,
    ``authors``: also the authors' own, :mod:`anomsynth.eval.authors`), ``calibrated_fprs`` (the
    operating point's ID pixel false-positive rates the calibrated-threshold figures use), ``bootstrap`` resamples
    and ``bootstrap_seed``, ``attribution`` (failure attribution of ``ours``), ``plots``, and the
    instruments ``samples`` (add ``ours[samples=N]``) and ``anytime`` (add ``ours[anytime=k/K]``).
    """

    dataset: str
    root: str
    out: str
    methods: list[str] | None = None
    n: int | None = None
    subset: str = "ood"
    split: str | None = None
    include_water: bool = False
    model: str = "default"
    device: str = AUTO  # auto: the first CUDA GPU, else the CPU (resolved by the engine)
    edit: EditConfig = field(default_factory=EditConfig)
    analysis: AnalyzerConfig = field(default_factory=eval_analysis_base)
    seed: int = 0
    bins: int = DEFAULT_BINS
    min_pred_size: int | None = None  # None: SMIYC's rule scaled to the image area (floor 4 px)
    min_gt_size: int | None = None
    metric_variant: str = "ours"
    calibrated_fprs: tuple[float, ...] = (0.01, 0.05)  # the operating point's ID pixel FPRs the figures use
    bootstrap: int = 1000
    bootstrap_seed: int = 0
    attribution: bool = True
    samples: int = 0  # > 0: add ours[samples=N]
    anytime: int = 0
    weight_frames: int | None = 2000
    fit_images: int = 200
    fit_samples: int = 50_000
    workers: int = 1
    ray_address: str | None = None
    gpus_per_worker: float = 0.0
    threads_per_worker: int | None = None
    progress: bool = True
    plots: bool = True

    def source(self) -> Source:
        return Source(self.dataset, self.root, self.subset, self.split, self.include_water)

    def fingerprint(self) -> dict:
        """The settings cached per-image results depend on (methods and n may change on resume)."""
        return {"format": RUN_FORMAT, "dataset": self.dataset, "root": str(Path(self.root).resolve()),
                "subset": self.subset, "split": self.split, "include_water": self.include_water,
                "model": self.model, "edit": dataclasses.asdict(self.edit),
                "analysis": json.loads(json.dumps(dataclasses.asdict(self.analysis), default=str)),
                "seed": self.seed, "fit_images": self.fit_images, "fit_samples": self.fit_samples,
                "weight_frames": self.weight_frames}


__all__ = ["EvalConfig", "RUN_FORMAT", "METRIC_VARIANTS", "eval_analysis_base"]
