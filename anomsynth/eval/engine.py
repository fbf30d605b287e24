"""The per-process engine: one denoiser, shared feature extractors, edits reused across methods.

:class:`Engine` computes the anomaly maps of a list of methods for one image at a time; it holds
what is expensive to build (the denoiser, feature extractors, one Detector per edit setting, one
Analyzer per analysis setting, fitted baselines). Each method kind (:class:`BaselineKind`,
:class:`OracleKind`, :class:`AnytimeKind`, :class:`DetectorKind`) has one ``map(method, work)``;
:meth:`Engine.process` loops over the methods of an image, which share its edits through
:class:`ImageWork`. Eval's analysis calls are :meth:`Engine.analyze` and :meth:`Engine.resegment`.
:class:`EngineActor` wraps the engine for Ray.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from anomsynth.analysis.analyze import Analyzer
from anomsynth.analysis.analyzer_config import AnalyzerConfig
from anomsynth.devices import resolve_device
from anomsynth.diffusion.edit_config import EditConfig
from anomsynth.errors import AnomsynthError
from anomsynth.eval.datasets import Item, Source
from anomsynth.eval.method_names import config_key, resolve_all
from anomsynth.eval.methods import Method


def _finite(a) -> np.ndarray:
    return np.nan_to_num(np.asarray(a, np.float32), nan=0.0, posinf=0.0, neginf=0.0)


class Engine:
    """Loads the denoiser once; builds one :class:`~anomsynth.pipeline.Detector` per distinct edit
    setting (all sharing the denoiser) and one Analyzer per analysis setting (all sharing the
    ``unet`` extractor); baselines come fitted in ``spec['baselines']``.
    """

    def __init__(self, spec: dict):
        self.spec = spec
        self.source = Source(**spec["source"])
        self.methods = list(resolve_all(spec["methods"]))
        self.edit_base = EditConfig(**spec["edit"])
        self.analysis_base = AnalyzerConfig(**spec["analysis"])
        self.device = str(resolve_device(spec["device"]))  # auto: the first CUDA GPU, else the CPU
        self._denoiser = None
        self._detectors: dict[str, object] = {}
        self._analyzers: dict[str, Analyzer] = {}
        self._extractors: dict[tuple, object] = {}
        self._baselines: dict[str, object] = {}

    @property
    def denoiser(self):
        if self._denoiser is None:
            from anomsynth.diffusion.loaders import load_model

            self._denoiser = load_model(self.spec["model"], self.device)
        return self._denoiser

    def extractor(self, name: str, weights: str | None = None):
        """Shared feature extractor; ``unet`` reuses the edit's denoiser."""
        key = (name, weights)
        if key not in self._extractors:
            if name == "unet" and weights is None:
                from anomsynth.analysis.unet_features import UNetFeatures

                self._extractors[key] = UNetFeatures(self.denoiser)
            else:
                from anomsynth.analysis.registry import load_features

                self._extractors[key] = load_features(name, weights, self.device)
        return self._extractors[key]

    def analyzer(self, config: AnalyzerConfig) -> Analyzer:
        """Shared analyzers; fused spaces use the calibration beside the model (as ``detect`` does)."""
        from anomsynth.pipeline import resolve_analysis

        key = config_key(config)
        if key not in self._analyzers:
            config = resolve_analysis(config, self.spec["model"], self.device)
            spaces = config.fusion if config.features == "fused" else (config.features,)
            extractors = {"unet": self.extractor("unet", None if config.features == "fused" else config.weights)} \
                if "unet" in spaces else {}
            self._analyzers[key] = Analyzer(config, extractors=extractors)
        return self._analyzers[key]

    def detector(self, edit: EditConfig, analysis: AnalyzerConfig):
        from anomsynth.pipeline import Detector, DetectorConfig

        key = config_key(edit) + config_key(analysis)
        if key not in self._detectors:
            config = DetectorConfig(model=self.spec["model"], edit=edit, analysis=analysis, device=self.device)
            detector = Detector(config, denoiser=self.denoiser, analyzer=self.analyzer(analysis),
                                domain_check=False)  # eval reports no domain verdict
            self._detectors[key] = detector
        return self._detectors[key]

    def baseline(self, method: Method):
        if method.name not in self._baselines:
            from anomsynth.eval.baselines import FeatureMapBaseline

            estimator = self.spec["baselines"][method.name]
            o = method.baseline_options
            self._baselines[method.name] = FeatureMapBaseline(
                estimator, self.extractor(o.get("features", "unet"), o.get("weights")),
                segments=o.get("segments", self.analysis_base.segments),
                superpixels=o.get("superpixels", self.analysis_base.superpixels),
                min_segment_area=o.get("min_segment_area", self.analysis_base.min_segment_area))
        return self._baselines[method.name]

    # the analysis calls of eval, in one place ----------------------------------------------
    def analyze(self, config: AnalyzerConfig, image: torch.Tensor, edits: torch.Tensor):
        """One input's analysis given its edits ``(N, 3, h, w)`` (every sample of a setting, or a
        clean twin ``(1, 3, H, W)``): each edit analysed, combined by the config's sample rule."""
        analyzer = self.analyzer(config)
        return analyzer.analyze_edits(analyzer.prepare(image, tuple(edits.shape[-2:])), edits, embedding="none")

    def resegment(self, config: AnalyzerConfig, image: torch.Tensor, raw: np.ndarray) -> np.ndarray:
        """A raw (pre-segment) score ``(H, W)`` averaged over ``config``'s segments of ``image``."""
        from anomsynth.analysis.segments import segment_mean

        return segment_mean(raw, self.analyzer(config).segment_levels(image)).astype(np.float32)

    # ------------------------------------------------------------------------------------------
    def kind(self, method: Method) -> MethodKind:
        """How ``method`` makes its map: a baseline, the oracle, an anytime point, or the detector."""
        if method.is_baseline:
            return BaselineKind(self)
        if method.is_oracle:
            return OracleKind(self)
        if method.anytime is not None and method.anytime[0] < method.anytime[1]:
            return AnytimeKind(self)
        return DetectorKind(self)

    def process(self, index: int, item, method_names: list[str], known_edits: dict | None = None) -> dict:
        """Maps of ``method_names`` for evaluation image ``index`` (its seed is seed + index).

        ``known_edits``: {edit key: {"edited": (N, 3, h, w) float32 (N samples), "seconds": float | None}} from the
        cache (a bare array is accepted too). Returns the label, the maps, the raw (pre-segment)
        scores of detector methods, per-method timings, and the edits made here with their times.
        """
        item = item if isinstance(item, Item) else Item(*item)
        image, label = self.source.load(item)
        work = ImageWork(item, image, int(self.spec["seed"]) + int(index))
        work.add_known(known_edits or {})
        by_name = {m.name: m for m in self.methods}
        maps, raws, timings = {}, {}, {}
        # anytime maps first: their run's final edit then serves the methods that share its settings
        for name in sorted(method_names, key=lambda n: by_name[n].anytime is None):
            method = by_name[name]
            made = self.kind(method).map(method, work)
            maps[name], timings[name] = made.anomaly, made.timing
            if made.raw is not None:
                raws[name] = made.raw
        return {"index": int(index), "name": item.name, "label": label.astype(np.uint8), "maps": maps,
                "raws": raws, "timings": timings, "edits": work.new_edits,
                "edit_seconds": {k: work.edit_seconds[k] for k in work.new_edits}}


@dataclass
class MethodMap:
    """One method's result on one image: the map ``(H, W)`` float32, its raw (pre-segment) score
    ``(H, W)`` or None, and its timing (``edit`` / ``analysis`` seconds, and what the cache keeps)."""

    anomaly: np.ndarray
    raw: np.ndarray | None
    timing: dict


@dataclass
class ImageWork:
    """What the methods of one image share: the edits per edit setting (``(N, 3, h, w)``, from the
    cache or made here), their times, raw scores per (edit, analysis up to the segments), and the
    anytime runs."""

    item: Item
    image: torch.Tensor
    seed: int
    edits: dict = field(default_factory=dict)
    edit_seconds: dict = field(default_factory=dict)
    new_edits: dict = field(default_factory=dict)  # made here: (N, 3, h, w) float32 arrays for the cache
    raw_by_analysis: dict = field(default_factory=dict)
    anytime_runs: dict = field(default_factory=dict)

    def add_known(self, known_edits: dict) -> None:
        for key, known in known_edits.items():
            known = known if isinstance(known, dict) else {"edited": known, "seconds": None}
            edited = torch.from_numpy(np.asarray(known["edited"]))
            self.edits[key] = edited[None] if edited.ndim == 3 else edited  # (N, 3, h, w): every sample
            self.edit_seconds[key] = known["seconds"]

    def add_made(self, key: str, detection) -> None:
        """Keep the edits of a detection made here (every sample) and their time."""
        self.edits[key] = detection.sample_edits
        self.new_edits[key] = detection.sample_edits.numpy().astype(np.float32)
        self.edit_seconds[key] = float(detection.timings["edit"])


class MethodKind:
    """One kind of method: ``map(method, work)`` -> :class:`MethodMap` for one image."""

    def __init__(self, engine: Engine):
        self.engine = engine

    def map(self, method: Method, work: ImageWork) -> MethodMap:
        raise NotImplementedError


class BaselineKind(MethodKind):
    """A fitted estimator on a feature space, + segments (no edit)."""

    def map(self, method: Method, work: ImageWork) -> MethodMap:
        started = time.perf_counter()
        anomaly = self.engine.baseline(method).anomaly_map(work.image)
        return MethodMap(anomaly, None, {"edit": 0.0, "analysis": time.perf_counter() - started})


class OracleKind(MethodKind):
    """The clean twin as the edit: what the analysis does given a perfect edit."""

    def map(self, method: Method, work: ImageWork) -> MethodMap:
        started = time.perf_counter()
        twin = self.engine.source.clean_twin(work.item)
        result = self.engine.analyze(method.analysis_config(self.engine.analysis_base), work.image, twin[None])
        return MethodMap(_finite(result.anomaly), _finite(result.raw_score),
                         {"edit": 0.0, "analysis": time.perf_counter() - started})


def _settings(engine: Engine, method: Method):
    """(edit config, analysis config, edit key, raw key) of a detector method."""
    edit, analysis = method.edit_config(engine.edit_base), method.analysis_config(engine.analysis_base)
    ekey = config_key(edit)
    return edit, analysis, ekey, (ekey, config_key(dataclasses.replace(analysis, segments="none")))


class AnytimeKind(MethodKind):
    """The map from mu0(x_t) after the k-th of K evenly spaced reverse steps (one run per image)."""

    def map(self, method: Method, work: ImageWork) -> MethodMap:
        from anomsynth.explore.anytime import detect_anytime

        edit, analysis, ekey, raw_key = _settings(self.engine, method)
        k, total = method.anytime
        run_key = (ekey, config_key(analysis), total)
        if run_key not in work.anytime_runs:
            work.anytime_runs[run_key] = run = detect_anytime(self.engine.detector(edit, analysis), work.image, total,
                                                              seed=work.seed)
            if ekey not in work.edits:
                work.add_made(ekey, run.detection)
            work.raw_by_analysis.setdefault(raw_key, run.detection.analysis.raw_score)
        run = work.anytime_runs[run_key]
        if len(run.maps) != total:  # fewer distinct points than K: K exceeds the step count
            raise AnomsynthError(f"--anytime {total} asks for more points than the {run.steps_done[-1]} "
                                 "reverse steps of the edit; use at most that many")
        return MethodMap(_finite(run.maps[k - 1]), None, {
            "edit": float(run.detection.timings["edit"]),
            "analysis": run.timings["anytime"] / max(1, len(run.maps) - 1), "edit_key": ekey,
            "steps_done": int(run.steps_done[k - 1]), "total_steps": int(run.steps_done[-1]),
            "t": int(run.timesteps[k - 1])})


class DetectorKind(MethodKind):
    """Edit + analysis: the whole pipeline once per edit setting, then the other analyses of the
    same edit (the raw score reused where only the segments differ)."""

    def map(self, method: Method, work: ImageWork) -> MethodMap:
        edit, analysis, ekey, raw_key = _settings(self.engine, method)
        seeds_meta = {"seeds": [work.seed + j for j in range(edit.samples)]} if edit.samples > 1 else {}
        if ekey not in work.edits:  # the whole pipeline, once per edit setting
            detection = self.engine.detector(edit, analysis).detect(work.image, seed=work.seed)
            work.add_made(ekey, detection)
            anomaly, raw = detection.anomaly, detection.analysis.raw_score
            analysis_seconds = detection.timings["analysis"]
        else:
            t0 = time.perf_counter()
            if raw_key in work.raw_by_analysis:  # same analysis up to the segments: reuse the raw score
                raw = work.raw_by_analysis[raw_key]
                anomaly = self.engine.resegment(analysis, work.image, raw)
            else:  # every sample's edit of this setting, the mean as the detector takes it
                result = self.engine.analyze(analysis, work.image, work.edits[ekey])
                anomaly, raw = result.anomaly, result.raw_score
            analysis_seconds = time.perf_counter() - t0
        work.raw_by_analysis[raw_key] = raw
        seconds = work.edit_seconds.get(ekey)
        return MethodMap(_finite(anomaly), _finite(raw), {
            "edit": float("nan") if seconds is None else float(seconds), "analysis": float(analysis_seconds),
            "edit_key": ekey, **seeds_meta})


class EngineActor:
    """Ray actor wrapper of :class:`Engine` (one per worker)."""

    def __init__(self, spec: dict):
        self.engine = Engine(spec)

    def process(self, index, item, method_names, known_edits=None):
        return self.engine.process(index, item, method_names, known_edits)


__all__ = ["Engine", "EngineActor", "MethodKind", "BaselineKind", "OracleKind", "AnytimeKind", "DetectorKind",
           "ImageWork", "MethodMap"]
