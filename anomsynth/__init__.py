"""anomsynth: anomalies by synthesis.

A diffusion model trained only on in-distribution images edits a test image so that it looks
in-distribution (similarity-guided reverse diffusion); the anomalies are what it had to change.

Layout: ``diffusion`` (schedules, denoisers, guidance, samplers, training), ``analysis``
(features, upsampling, scores, segments), ``world`` (procedural off-road scenes), ``data``
(dataset readers and class tables), ``cli`` (``python -m anomsynth``).
"""

from anomsynth.errors import AnomsynthError

__version__ = "0.4.0"  # the one version string (pyproject.toml reads it)
__all__ = ["AnomsynthError", "__version__"]
