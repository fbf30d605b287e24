"""The per-process engine: one denoiser, shared feature extractors, edits reused across methods.

:class:`Engine` computes the anomaly maps of a list of methods for one image at a time; it holds
what is expensive to build (the denoiser, feature extractors, one Detector per edit setting, one
Analyzer per analysis setting, fitted baselines). :class:`EngineActor` wraps it for Ray.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch

from anomsynth.analysis.analyze import Analyzer
from anomsynth.analysis.analyzer_config import AnalyzerConfig
from anomsynth.analysis.results import analyze_samples, combine_analyses
from anomsynth.diffusion.edit import EditConfig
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
        self.device = spec["device"]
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
            self._detectors[key] = Detector(config, denoiser=self.denoiser, analyzer=self.analyzer(analysis))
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

    def process(self, index: int, item, method_names: list[str], known_edits: dict | None = None) -> dict:
        """Maps of ``method_names`` for evaluation image ``index`` (its seed is seed + index).

        ``known_edits``: {edit key: {"edited": (N, 3, h, w) float32 (N samples), "seconds": float | None}} from the
        cache (a bare array is accepted too). Returns the label, the maps, the raw (pre-segment)
        scores of detector methods, per-method timings, and the edits made here with their times.
        """
        from anomsynth.analysis.segments import segment_mean

        item = item if isinstance(item, Item) else Item(*item)
        image, label = self.source.load(item)
        seed = int(self.spec["seed"]) + int(index)
        by_name = {m.name: m for m in self.methods}
        edits, edit_seconds = {}, {}
        for key, known in (known_edits or {}).items():
            known = known if isinstance(known, dict) else {"edited": known, "seconds": None}
            edited = torch.from_numpy(np.asarray(known["edited"]))
            edits[key] = edited[None] if edited.ndim == 3 else edited  # (N, 3, h, w): every sample
            edit_seconds[key] = known["seconds"]
        new_edits, raw_by_analysis, maps, raws, timings = {}, {}, {}, {}, {}
        anytime_runs: dict[tuple, object] = {}
        # anytime maps first: their run's final edit then serves the methods that share its settings
        for name in sorted(method_names, key=lambda n: by_name[n].anytime is None):
            method = by_name[name]
            started = time.perf_counter()
            if method.is_baseline:
                maps[name] = self.baseline(method).anomaly_map(image)
                timings[name] = {"edit": 0.0, "analysis": time.perf_counter() - started}
                continue
            if method.is_oracle:  # the clean twin as the edit: what the analysis does given a perfect edit
                result = self.analyzer(method.analysis_config(self.analysis_base))(
                    image, self.source.clean_twin(item), embedding="none")
                maps[name], raws[name] = _finite(result.anomaly), _finite(result.raw_score)
                timings[name] = {"edit": 0.0, "analysis": time.perf_counter() - started}
                continue
            edit = method.edit_config(self.edit_base)
            analysis = method.analysis_config(self.analysis_base)
            ekey = config_key(edit)
            raw_key = (ekey, config_key(dataclasses.replace(analysis, segments="none")))
            if method.anytime is not None and method.anytime[0] < method.anytime[1]:
                from anomsynth.explore.anytime import detect_anytime

                k, total = method.anytime
                run_key = (ekey, config_key(analysis), total)
                if run_key not in anytime_runs:
                    anytime_runs[run_key] = run = detect_anytime(self.detector(edit, analysis), image, total, seed=seed)
                    if ekey not in edits:
                        edits[ekey] = run.detection.sample_edits
                        new_edits[ekey] = run.detection.sample_edits.numpy().astype(np.float32)
                        edit_seconds[ekey] = float(run.detection.timings["edit"])
                    raw_by_analysis.setdefault(raw_key, run.detection.analysis.raw_score)
                run = anytime_runs[run_key]
                if len(run.maps) != total:  # fewer distinct points than K: K exceeds the step count
                    raise AnomsynthError(f"--anytime {total} asks for more points than the {run.steps_done[-1]} "
                                         "reverse steps of the edit; use at most that many")
                maps[name] = _finite(run.maps[k - 1])
                timings[name] = {"edit": float(run.detection.timings["edit"]),
                                 "analysis": run.timings["anytime"] / max(1, len(run.maps) - 1), "edit_key": ekey,
                                 "steps_done": int(run.steps_done[k - 1]), "total_steps": int(run.steps_done[-1]),
                                 "t": int(run.timesteps[k - 1])}
                continue
            seeds_meta = {"seeds": [seed + j for j in range(edit.samples)]} if edit.samples > 1 else {}
            if ekey not in edits:  # the whole pipeline, once per edit setting
                detection = self.detector(edit, analysis).detect(image, seed=seed)
                edits[ekey] = detection.sample_edits
                new_edits[ekey] = detection.sample_edits.numpy().astype(np.float32)
                edit_seconds[ekey] = float(detection.timings["edit"])
                result_map, raw = detection.anomaly, detection.analysis.raw_score
                analysis_seconds = detection.timings["analysis"]
            else:
                analyzer = self.analyzer(analysis)
                t0 = time.perf_counter()
                if raw_key in raw_by_analysis:  # same analysis up to the segments: reuse the raw score
                    raw = raw_by_analysis[raw_key]
                    result_map = segment_mean(raw, analyzer.segment_levels(image)).astype(np.float32)
                else:  # every sample's edit of this setting, the mean as the detector takes it
                    result = combine_analyses(analyze_samples(analyzer, image, edits[ekey], embedding="none"),
                                              analysis.sample_rule)
                    result_map, raw = result.anomaly, result.raw_score
                analysis_seconds = time.perf_counter() - t0
            raw_by_analysis[raw_key] = raw
            maps[name] = _finite(result_map)
            raws[name] = _finite(raw)
            seconds = edit_seconds.get(ekey)
            timings[name] = {"edit": float("nan") if seconds is None else float(seconds),
                             "analysis": float(analysis_seconds), "edit_key": ekey, **seeds_meta}
        return {"index": int(index), "name": item.name, "label": label.astype(np.uint8), "maps": maps,
                "raws": raws, "timings": timings, "edits": new_edits,
                "edit_seconds": {k: edit_seconds[k] for k in new_edits}}


class EngineActor:
    """Ray actor wrapper of :class:`Engine` (one per worker)."""

    def __init__(self, spec: dict):
        self.engine = Engine(spec)

    def process(self, index, item, method_names, known_edits=None):
        return self.engine.process(index, item, method_names, known_edits)


__all__ = ["Engine", "EngineActor"]
