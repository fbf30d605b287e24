"""Lockstep comparison of guidance modes: every mode from the same initial noise and the same
per-step noise, then the same analysis.

Lockstep comes from the sampler: noise is drawn from one CPU generator per sample, seeded by the
seed, in the same order every step, whatever the guidance mode. So runs of different modes with
the same seed share the initial noise and every per-step noise draw; they differ only through
their guidance. The modes run one after the other; each step's x_t and mu0(x_t) are kept (small:
the model's resolution) to measure how far the trajectories drift apart.

Divergence: for every *pair* of modes (a, b), per step, the RMS over all values (model range
[-1, 1]) of x_t(a) - x_t(b) and of mu0(a) - mu0(b).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from itertools import combinations

import numpy as np
import torch

from anomsynth.diffusion.edit import edit_images, sample_batch
from anomsynth.diffusion.guidance import get_guidance
from anomsynth.diffusion.sampler import StepRecord
from anomsynth.errors import AnomsynthError
from anomsynth.pipeline import Detector

ModeCallback = Callable[[str, StepRecord], "bool | None"]


def mode_label(mode: str, strength: float) -> str:
    """A guidance mode with its strength, as the app and ``compare`` label runs: ``reverse 3e3``;
    ``none`` alone (without guidance a strength means nothing)."""
    if mode == "none":
        return "none"
    return f"{mode} {strength:.0e}".replace("e+0", "e")


@dataclass
class ModeRun:
    """One mode's run: the edit (3, H, W) in [0, 1] at the input's size and at the model's
    (3, h, w), its anomaly map (H, W) float32, and its trajectory (S, 3, h, w) in [-1, 1]."""

    mode: str
    edited: torch.Tensor
    edited_model: torch.Tensor
    anomaly: np.ndarray
    x_t: torch.Tensor
    mu0: torch.Tensor
    timesteps: list[int]  # paper t of each step
    grad_norm: list[float]


@dataclass
class CompareResult:
    input: torch.Tensor
    seed: int
    runs: dict[str, ModeRun]
    segment_ids: np.ndarray
    timings: dict[str, float] = field(default_factory=dict)
    stopped: bool = False

    @property
    def modes(self) -> list[str]:
        return list(self.runs)

    def divergence(self) -> dict:
        """``{"steps": [...], "t": [...], "pairs": {"a vs b": {"x_t": [...], "mu0": [...]}}}``:
        per-step RMS distances of every pair of modes (steps all modes completed)."""
        runs = list(self.runs.values())
        steps = min(len(r.timesteps) for r in runs) if runs else 0
        pairs = {}
        for a, b in combinations(runs, 2):
            pairs[f"{a.mode} vs {b.mode}"] = {
                "x_t": rms_per_step(a.x_t[:steps], b.x_t[:steps]),
                "mu0": rms_per_step(a.mu0[:steps], b.mu0[:steps]),
            }
        return {"steps": list(range(steps)), "t": runs[0].timesteps[:steps] if runs else [], "pairs": pairs}


def rms_per_step(a: torch.Tensor, b: torch.Tensor) -> list[float]:
    """(S, ...) x2 -> S root-mean-square differences."""
    return (a.double() - b.double()).flatten(1).square().mean(1).sqrt().tolist()


def parse_modes(text: str | Sequence[str]) -> list[str]:
    """'reverse,forward' -> ['reverse', 'forward'] (checked, no duplicates)."""
    modes = [m.strip() for m in text.split(",")] if isinstance(text, str) else list(text)
    modes = [m for m in modes if m]
    if not modes:
        raise AnomsynthError("name at least one guidance mode, e.g. --guidance reverse,forward")
    for m in modes:
        get_guidance(m)
    if len(set(modes)) != len(modes):
        raise AnomsynthError(f"each guidance mode once, got {','.join(modes)}")
    return modes


def compare_modes(detector: Detector, image: torch.Tensor, modes: Sequence[str], seed: int | None = None,
                  callback: ModeCallback | None = None) -> CompareResult:
    """Edit ``image`` (3, H, W) in [0, 1] with each guidance mode (the detector's other edit
    settings, one seed), analyse every edit against the input (prepared once: its segments
    and content null). ``callback(mode, record)`` sees every step; True stops the whole comparison
    (modes not run are left out)."""
    modes = parse_modes(modes)
    seed = detector.config.edit.seed if seed is None else int(seed)
    started = time.perf_counter()
    edits, stopped, trajectories = {}, False, {}
    for mode in modes:
        x_t, mu0, ts, norms = [], [], [], []

        def on_step(record: StepRecord, mode=mode) -> bool | None:
            x_t.append(record.x_t[0].detach().float().cpu())
            mu0.append(record.x0_hat[0].detach().float().cpu())
            ts.append(int(record.t))
            norms.append(float(record.grad_norm[0]))
            return callback(mode, record) if callback is not None else None

        config = replace(detector.config.edit, guidance=mode)
        batch, seeds = sample_batch([image], [seed], config.samples)
        result = edit_images(detector.denoiser, batch, config, seeds, on_step)
        edits[mode] = result
        trajectories[mode] = (torch.stack(x_t), torch.stack(mu0), ts, norms)
        if result.stopped:
            stopped = True
            break
    edited_at = time.perf_counter()
    analyzer = detector.analyzer
    prepared = analyzer.prepare(image, tuple(next(iter(edits.values())).edited_model.shape[-2:]))
    maps = [analyzer.analyze_edits(prepared, edits[m].edited_model, embedding="none").anomaly  # as detect does
            for m in edits]
    runs = {m: ModeRun(m, edits[m].edited[0], edits[m].edited_model[0], maps[k], *trajectories[m])
            for k, m in enumerate(edits)}
    timings = {"edit": edited_at - started, "analysis": time.perf_counter() - edited_at}
    return CompareResult(image, seed, runs, prepared.segment_ids, timings, stopped)
