"""The whole method behind one object: image -> guided edit -> analysis -> anomaly map.

``Detector(DetectorConfig(...)).detect(image)`` is what the ``detect`` command, the evaluation
harness and the app call; there is no second implementation anywhere. Models load lazily, once
per Detector, and are reused across calls.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from anomsynth import settings
from anomsynth.analysis.analyze import Analyzer
from anomsynth.analysis.analyzer_config import AnalyzerConfig
from anomsynth.analysis.operating_point import OperatingPoint
from anomsynth.analysis.results import AnalysisResult, PreparedInput
from anomsynth.devices import AUTO, DEVICE_HELP
from anomsynth.diffusion.denoiser import Denoiser
from anomsynth.diffusion.edit import edit_images, sample_batch
from anomsynth.diffusion.edit_config import EditConfig
from anomsynth.diffusion.loaders import load_model
from anomsynth.diffusion.sampler import StepRecord
from anomsynth.domain import DomainReport, check_domain, load_domain_calibration, model_directory
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import load_image, resize
from anomsynth.settings import setting


def default_analysis() -> AnalyzerConfig:
    """Offline defaults (chosen on validation scenes, docs/experiments/analysis-defaults.md): CIELAB colour, texture
    and the RGB
    difference, compared at the edit's resolution, each calibrated against its content null and
    averaged; parameter-free bilateral upsampling of the map; superpixel segments at four scales.
    The same as ``AnalyzerConfig()``."""
    return AnalyzerConfig()


def resolve_analysis(analysis: AnalyzerConfig, model: str | Path, device: str | torch.device = "cpu") -> AnalyzerConfig:
    """A copy of ``analysis`` (the caller's config is never changed) with the device and, for fused
    features without a calibration file, the ``calibration.json`` beside the model if it has one."""
    from anomsynth.analysis.fusion import calibration_path

    analysis = dataclasses.replace(analysis, device=str(device))
    if analysis.calibration is None and analysis.features == "fused":
        found = calibration_path(model)
        analysis = dataclasses.replace(analysis, calibration=None if found is None else str(found))
    return analysis


@dataclass
class DetectorConfig(settings.JsonSettings):
    """The whole method's settings: the model (a spec for :func:`load_model`), the edit, the
    analysis, the device (``auto``: the first CUDA GPU, else the CPU). Saved and read as JSON
    (``to_json`` / ``from_json`` / ``save``); ``detect`` writes it into ``detect.json``, which
    :func:`load_detect_settings` reads back."""

    model: str = setting("default", "the model: default (built-in), a model folder, a model-N.pt, a hub id")
    edit: EditConfig = setting(help="the edit's settings", default_factory=EditConfig, cli=None)
    analysis: AnalyzerConfig = setting(help="the analysis' settings", default_factory=default_analysis, cli=None)
    device: str = setting(AUTO, DEVICE_HELP)

    _what = "detector setting"

    def __post_init__(self):
        if isinstance(self.model, Path):
            self.model = str(self.model)
        settings.check(self)


def load_detect_settings(source: str | Path) -> DetectorConfig:
    """The :class:`DetectorConfig` of a ``detect.json`` (a file or its text): its ``model``,
    ``edit``, ``analysis`` and ``device`` entries (the rest of it is the run's record)."""
    record = settings.read_json(source)
    if not isinstance(record, dict):
        raise AnomsynthError(f"{source} holds no detect settings (a JSON object is needed)")
    names = [f.name for f in dataclasses.fields(DetectorConfig)]
    return DetectorConfig.from_dict({name: record[name] for name in names if name in record})


@dataclass
class Detection:
    """One image's result. Images (3, H, W) in [0, 1] at the input's size.

    With N samples (``EditConfig.samples``) the edit shown (``edited``, ``composite``) is sample
    0's; ``analysis`` is the N analyses combined by the analysis' ``sample_rule`` (the mean by default);
    ``sample_edits`` (N, 3, h, w), ``sample_edited`` (N x (3, H, W)) and ``sample_maps`` (N, H, W)
    hold every sample.
    """

    input: torch.Tensor
    edited: torch.Tensor
    edited_model: torch.Tensor  # (3, h, w) at the model's resolution (sample 0)
    analysis: AnalysisResult
    timings: dict[str, float]
    stopped: bool = False
    composite: torch.Tensor | None = None  # (3, H, W) the input plus the upsampled change (detail kept)
    sample_edits: torch.Tensor | None = None  # (N, 3, h, w) every sample's edit at the model's resolution
    sample_edited: list[torch.Tensor] = field(default_factory=list)  # each (3, H, W): every sample's edit resized
    sample_maps: np.ndarray | None = None  # (N, H, W) float32 every sample's map
    seeds: list[int] = field(default_factory=list)  # the N samples' seeds
    domain: DomainReport | None = None  # is the input in the model's world? (None: the model has no domain.json)
    prepared: PreparedInput | None = None  # the input as the analysis prepared it (Analyzer.prepare), for more edits

    @property
    def anomaly(self) -> np.ndarray:
        """(H, W) float32 anomaly score, higher = more anomalous (the samples combined)."""
        return self.analysis.anomaly

    @property
    def uncertainty(self) -> np.ndarray:
        """(H, W) float32: per-pixel standard deviation of the samples' maps (0 for one sample)."""
        maps = self.sample_maps if self.sample_maps is not None else self.anomaly[None]
        return np.std(maps, axis=0).astype(np.float32)


class Detector:
    """Edits and analyses images with one :class:`DetectorConfig`; the model and the analysis
    networks load on first use. ``domain_check=False``: no domain verdict (``Detection.domain``
    None; the maps do not change), for callers that do not report one, e.g. ``eval``."""

    def __init__(self, config: DetectorConfig | None = None, denoiser: Denoiser | None = None,
                 analyzer: Analyzer | None = None, domain_check: bool = True):
        self.config = config or DetectorConfig()
        self._denoiser = denoiser
        self._analyzer = analyzer
        self._domain = ... if domain_check else None  # the model's DomainCalibration or None, read once
        self._operating_point = ...  # the calibration's OperatingPoint or None, read once

    @property
    def denoiser(self) -> Denoiser:
        if self._denoiser is None:
            self._denoiser = load_model(self.config.model, self.config.device)
        return self._denoiser

    @property
    def domain_calibration(self):
        """The model's ``domain.json`` (:mod:`anomsynth.domain`), or None where it has none (or
        the detector was made with ``domain_check=False``)."""
        if self._domain is ...:
            found = load_domain_calibration(model_directory(self.config.model))
            self._domain = found if found is not None and found.applies_to(self.denoiser) else None
        return self._domain

    def check_domain(self, image: torch.Tensor) -> DomainReport | None:
        """Is ``image`` ((3, H, W) in [0, 1]) in the model's world? None: the model has no domain.json."""
        calibration = self.domain_calibration
        return None if calibration is None else check_domain(image, self.denoiser, calibration)

    @property
    def operating_point(self) -> OperatingPoint | None:
        """The calibration's operating point (thresholds at ID pixel false-positive rates), or None
        where the analysis is not fused, has no calibration, or its calibration has none."""
        from anomsynth.analysis.fusion import Calibration

        if self._operating_point is ...:
            analysis = self.analysis_config()
            fused = analysis.features == "fused" and analysis.calibration is not None  # a map the point describes
            self._operating_point = Calibration.load(analysis.calibration).operating_point if fused else None
        return self._operating_point

    def analysis_config(self) -> AnalyzerConfig:
        """The analysis settings as this detector runs them (see :func:`resolve_analysis`)."""
        return resolve_analysis(self.config.analysis, self.config.model, self.config.device)

    @property
    def analyzer(self) -> Analyzer:
        if self._analyzer is None:
            analysis = self.analysis_config()
            extractors = {}
            uses_unet = "unet" in (analysis.fusion if analysis.features == "fused" else (analysis.features,))
            if uses_unet and (analysis.weights is None or analysis.features == "fused"):
                from anomsynth.analysis.unet_features import UNetFeatures

                extractors["unet"] = UNetFeatures(self.denoiser)  # the same model as the edit, loaded once
            self._analyzer = Analyzer(analysis, extractors=extractors)
        return self._analyzer

    def detect(self, image: torch.Tensor | str | Path, seed: int | None = None,
               callback: Callable[[StepRecord], bool | None] | None = None) -> Detection:
        """Edit and analyse one image ((3, H, W) in [0, 1], or a file)."""
        return self.detect_many([image], None if seed is None else [seed], callback)[0]

    def detect_many(self, images: Sequence[torch.Tensor | str | Path], seeds: Sequence[int] | None = None,
                    callback: Callable[[StepRecord], bool | None] | None = None) -> list[Detection]:
        """Edit a batch together (one sampler run of every image's samples), then analyse each
        image: prepared once (:meth:`Analyzer.prepare`), its samples' edits scored and combined
        (:meth:`Analyzer.analyze_edits`; see :class:`Detection`)."""
        tensors = [image if isinstance(image, torch.Tensor) else load_image(image) for image in images]
        edit = self.config.edit
        seeds = [edit.seed + k for k in range(len(tensors))] if seeds is None else [int(s) for s in seeds]
        n = int(edit.samples)
        started = time.perf_counter()
        denoiser = self.denoiser
        loaded = time.perf_counter()
        batch, batch_seeds = sample_batch(tensors, seeds, n)
        result = edit_images(denoiser, batch, edit, batch_seeds, callback)
        edited_at = time.perf_counter()
        detections = []
        for k, image in enumerate(tensors):
            analysis_started = time.perf_counter()
            rows = slice(k * n, (k + 1) * n)
            prepared = self.analyzer.prepare(image, tuple(result.edited_model.shape[-2:]))
            analysis = self.analyzer.analyze_edits(prepared, result.edited_model[rows])
            timings = {"load_model": loaded - started, "edit": (edited_at - loaded) / len(tensors),
                       **analysis.timings, "analysis": time.perf_counter() - analysis_started}
            first = k * n
            domain_started = time.perf_counter()
            domain = self.check_domain(image)
            timings["domain"] = time.perf_counter() - domain_started
            detections.append(Detection(
                image, result.edited[first], result.edited_model[first], analysis, timings, result.stopped,
                result.composites[first], sample_edits=result.edited_model[rows], sample_edited=result.edited[rows],
                sample_maps=analysis.sample_maps, seeds=batch_seeds[rows], domain=domain, prepared=prepared))
        return detections

    def with_edit(self, **changes) -> Detector:
        """A detector sharing this one's loaded models, with some edit settings changed."""
        config = dataclasses.replace(self.config, edit=dataclasses.replace(self.config.edit, **changes))
        detector = Detector(config, denoiser=self._denoiser or self.denoiser, analyzer=self._analyzer)
        detector._domain = self._domain
        return detector


def calibrate(detector: Detector, images: Sequence[torch.Tensor | str | Path], seeds: Sequence[int] | None = None,
              source: dict | None = None, callback: Callable[[int, int], None] | None = None,
              content_pixels: int = 30000, neighbours: int = 16):
    """Null statistics of every space the detector fuses, from *in-distribution* images and
    their edits (nothing to find there): a :class:`~anomsynth.analysis.fusion.Calibration`, with
    a content null of ``content_pixels`` null pixels (0: none; see
    :mod:`anomsynth.analysis.content_null`) measured at the resolution the spaces compare at, and
    the operating point of the final maps those images get with this new calibration (their
    edits analysed again with it, :class:`~anomsynth.analysis.operating_point.OperatingPoint`).

    The images are edited one by one with the detector's settings (seed k for image k by
    default); ``callback(done, total)`` reports progress.
    """
    from anomsynth.analysis.content_null import ContentNull
    from anomsynth.analysis.fusion import Calibration, null_stats

    images = [image if isinstance(image, torch.Tensor) else load_image(image) for image in images]
    if not images:
        raise AnomsynthError("calibration needs at least one in-distribution image")
    maps: dict[str, list[np.ndarray]] = {}
    compared_images, compared_maps = [], {}
    edits = []  # per image: its samples' edits (N, 3, h, w) and segment levels, analysed again below
    for k, image in enumerate(images):
        detection = detector.detect(image, seed=k if seeds is None else seeds[k])
        edits.append((detection.sample_edits, detection.analysis.segment_levels))
        compared = detection.prepared.guide  # the input as the spaces compare it (Analyzer.prepare)
        compared_images.append(compared)
        for space, raw in detection.analysis.space_scores.items():
            maps.setdefault(space, []).append(raw)
            raw_compared = resize(
                torch.from_numpy(np.asarray(raw, np.float32))[None], tuple(compared.shape[-2:]), clamp=False
            )
            compared_maps.setdefault(space, []).append(raw_compared[0].numpy())
        if callback is not None:
            callback(k + 1, len(images))
    edit = detector.config.edit
    content = None
    if content_pixels > 0:
        content = ContentNull.fit(compared_images, compared_maps, content_pixels, neighbours)
    info = {"images": len(images), "edit": dataclasses.asdict(edit), **(source or {})}
    if content is not None:
        info["content_null"] = {"pixels": len(content.descriptors), "neighbours": content.neighbours}
    calibration = Calibration({space: null_stats(raw) for space, raw in maps.items()}, info, content)
    with tempfile.TemporaryDirectory() as folder:  # the maps as a detector that loads this file makes them
        saved = str(calibration.save(Path(folder) / "calibration.json"))
        config = dataclasses.replace(detector.config, analysis=dataclasses.replace(detector.config.analysis,
                                                                                   calibration=saved))
        analyzer = Detector(config, denoiser=detector.denoiser).analyzer
        final = [analyzer.analyze_edits(analyzer.prepare(image, tuple(sample_edits.shape[-2:]), levels),
                                        sample_edits, embedding="none").anomaly
                 for image, (sample_edits, levels) in zip(images, edits)]
    calibration.operating_point = OperatingPoint.from_maps(final)
    return calibration


def operating_point(detector: Detector, images: Sequence[torch.Tensor | str | Path],
                    seeds: Sequence[int] | None = None,
                    callback: Callable[[int, int], None] | None = None) -> OperatingPoint:
    """The operating point of the detector as it is (its calibration unchanged): the final maps
    (``Detection.anomaly``) of *in-distribution* images, edited one by one (seed k for image k
    by default, as :func:`calibrate`)."""
    images = [image if isinstance(image, torch.Tensor) else load_image(image) for image in images]
    if not images:
        raise AnomsynthError("an operating point needs at least one in-distribution image")
    final = []
    for k, image in enumerate(images):
        final.append(detector.detect(image, seed=k if seeds is None else seeds[k]).anomaly)
        if callback is not None:
            callback(k + 1, len(images))
    return OperatingPoint.from_maps(final)
