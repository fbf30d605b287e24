"""anomsynth: anomalies by synthesis.

A diffusion model trained only on in-distribution images edits a test image so that it looks
in-distribution (similarity-guided reverse diffusion); the anomalies are what it had to change.

The front door::

    from anomsynth import Detector, DetectorConfig, EditConfig, AnalyzerConfig, load_model

    detection = Detector(DetectorConfig(edit=EditConfig(samples=2))).detect("scene.png")
    detection.anomaly  # (H, W) float32, higher = more anomalous

These names load on first use (``import anomsynth`` stays cheap: no torch until one is asked
for). Every config saves and reads JSON (``to_json`` / ``from_json`` / ``save``) and checks its
values on creation; ``load_detect_settings`` reads the settings back out of a ``detect.json``.

Layout: ``diffusion`` (schedules, denoisers, guidance, samplers, training), ``analysis``
(features, upsampling, scores, segments), ``world`` (procedural off-road scenes), ``data``
(dataset readers and class tables), ``cli`` (``python -m anomsynth``), ``ui`` (the app).
"""

from __future__ import annotations

import importlib

from anomsynth.errors import AnomsynthError

__version__ = "0.1.0"

# name -> the module that defines it (imported on first access)
_FRONT_DOOR = {
    "Detector": "anomsynth.pipeline",
    "DetectorConfig": "anomsynth.pipeline",
    "Detection": "anomsynth.pipeline",
    "load_detect_settings": "anomsynth.pipeline",
    "EditConfig": "anomsynth.diffusion.edit_config",
    "AnalyzerConfig": "anomsynth.analysis.analyzer_config",
    "DDPMPytorchSettings": "anomsynth.diffusion.ddpm_checkpoints",
    "load_model": "anomsynth.diffusion.loaders",
}
__all__ = ["AnomsynthError", "__version__", *_FRONT_DOOR]


def __getattr__(name: str):
    if name in _FRONT_DOOR:
        value = getattr(importlib.import_module(_FRONT_DOOR[name]), name)
        globals()[name] = value  # later lookups skip this function
        return value
    raise AttributeError(f"module 'anomsynth' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_FRONT_DOOR))
