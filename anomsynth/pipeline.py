"""The whole method behind one object: image -> guided edit -> analysis -> anomaly map.

``Detector(DetectorConfig(...)).detect(image)`` is what the ``detect`` command, the evaluation
harness and the app call; there is no second implementation anywhere. Models load lazily, once
per Detector, and are reused across calls.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from anomsynth.analysis.analyze import AnalysisResult, Analyzer, AnalyzerConfig
from anomsynth.diffusion.edit import EditConfig, edit_images
from anomsynth.diffusion.models import Denoiser, load_model
from anomsynth.diffusion.sampler import StepRecord
from anomsynth.imageio import load_image


def default_analysis() -> AnalyzerConfig:
    """Offline defaults: the diffusion model's own features, JBU, superpixel segments."""
    return AnalyzerConfig(features="unet", upsample="jbu", segments="superpixel")


@dataclass
class DetectorConfig:
    model: str = "default"
    edit: EditConfig = field(default_factory=EditConfig)
    analysis: AnalyzerConfig = field(default_factory=default_analysis)
    device: str = "cpu"


@dataclass
class Detection:
    """One image's result. Images (3, H, W) in [0, 1] at the input's size."""

    input: torch.Tensor
    edited: torch.Tensor
    edited_model: torch.Tensor  # (3, h, w) at the model's resolution
    analysis: AnalysisResult
    timings: dict[str, float]
    stopped: bool = False

    @property
    def anomaly(self) -> np.ndarray:
        """(H, W) float32 anomaly score, higher = more anomalous."""
        return self.analysis.anomaly


class Detector:
    def __init__(self, config: DetectorConfig | None = None, denoiser: Denoiser | None = None,
                 analyzer: Analyzer | None = None):
        self.config = config or DetectorConfig()
        self._denoiser = denoiser
        self._analyzer = analyzer

    @property
    def denoiser(self) -> Denoiser:
        if self._denoiser is None:
            self._denoiser = load_model(self.config.model, self.config.device)
        return self._denoiser

    @property
    def analyzer(self) -> Analyzer:
        if self._analyzer is None:
            analysis = self.config.analysis
            analysis.device = str(self.config.device)
            extractor = None
            if analysis.features == "unet" and analysis.weights is None:
                from anomsynth.analysis.unet_features import UNetFeatures

                extractor = UNetFeatures(self.denoiser)  # the same model as the edit, loaded once
            self._analyzer = Analyzer(analysis, extractor=extractor)
        return self._analyzer

    def detect(self, image: torch.Tensor | str | Path, seed: int | None = None,
               callback: Callable[[StepRecord], bool | None] | None = None) -> Detection:
        """Edit and analyse one image ((3, H, W) in [0, 1], or a file)."""
        return self.detect_many([image], None if seed is None else [seed], callback)[0]

    def detect_many(self, images: Sequence[torch.Tensor | str | Path], seeds: Sequence[int] | None = None,
                    callback: Callable[[StepRecord], bool | None] | None = None) -> list[Detection]:
        """Edit a batch together (one sampler run), then analyse each image."""
        tensors = [image if isinstance(image, torch.Tensor) else load_image(image) for image in images]
        started = time.perf_counter()
        denoiser = self.denoiser
        loaded = time.perf_counter()
        result = edit_images(denoiser, tensors, self.config.edit, seeds, callback)
        edited_at = time.perf_counter()
        detections = []
        for k, image in enumerate(tensors):
            analysis_started = time.perf_counter()
            analysis = self.analyzer(image, result.edited_model[k])
            timings = {"load_model": loaded - started, "edit": (edited_at - loaded) / len(tensors),
                       **analysis.timings, "analysis": time.perf_counter() - analysis_started}
            detections.append(Detection(image, result.edited[k], result.edited_model[k], analysis, timings, result.stopped))
        return detections
