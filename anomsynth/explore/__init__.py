"""Instruments built on the detector: uncertainty over seeds, lockstep comparison of guidance
modes, anytime maps, strength x start sweeps, and their figures.

Each instrument is a library function returning a result object (``uncertainty.detect_samples``,
``compare.compare_modes``, ``anytime.detect_anytime``, ``sweep.sweep``); the CLI commands and the
app are thin layers over them.
"""
