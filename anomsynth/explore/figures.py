"""Matplotlib figures of the instruments (titles, axes, colourbars), written as PNG files.

Uses ``matplotlib.figure.Figure`` directly (no pyplot state), so figures can be drawn from
several threads (the app's requests).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from matplotlib.figure import Figure

CMAP = "inferno"


def _rgb(image: torch.Tensor) -> np.ndarray:
    """(3, H, W) in [0, 1] -> (H, W, 3) float for imshow."""
    return image.detach().float().clamp(0, 1).permute(1, 2, 0).cpu().numpy()


def _save(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    return path


def _image_axis(ax, picture, title: str, **kwargs):
    shown = ax.imshow(picture, **kwargs)
    ax.set_title(title, fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])
    return shown


def _shared_range(maps) -> tuple[float, float]:
    lo = float(min(np.nanmin(m) for m in maps))
    hi = float(max(np.nanmax(m) for m in maps))
    return lo, hi if hi > lo else lo + 1e-6


def samples_figure(result, path) -> Path:
    """input | the map (the N maps combined by the sample rule) | std map | the N edits (a second
    row when N > 4)."""
    n = len(result.edited)
    cols = 3 + min(n, 4)
    rows = 1 + (max(0, n - 4) + cols - 1) // cols
    fig = Figure(layout="constrained", figsize=(2.6 * cols, 2.4 * rows))
    axes = fig.subplots(rows, cols, squeeze=False)
    _image_axis(axes[0, 0], _rgb(result.input), "input")
    shown = _image_axis(axes[0, 1], result.anomaly, f"{result.rule} of {n} maps", cmap=CMAP)
    fig.colorbar(shown, ax=axes[0, 1], shrink=0.8, label="anomaly")
    shown = _image_axis(axes[0, 2], result.std, f"std over {n} seeds", cmap="viridis")
    fig.colorbar(shown, ax=axes[0, 2], shrink=0.8, label="std")
    slots = [(0, 3 + k) for k in range(min(n, 4))] + [(r, c) for r in range(1, rows) for c in range(cols)]
    for k, (r, c) in enumerate(slots):
        if k < n:
            _image_axis(axes[r, c], _rgb(result.edited[k]), f"edit, seed {result.seeds[k]}")
        else:
            axes[r, c].axis("off")
    fig.suptitle("Uncertainty over seeds")
    return _save(fig, path)


def compare_figure(result, path) -> Path:
    """Row 1: input and each mode's edit; row 2: each mode's map on ONE shared colour scale."""
    modes = result.modes
    cols = len(modes) + 1
    fig = Figure(layout="constrained", figsize=(2.6 * cols, 4.8))
    axes = fig.subplots(2, cols, squeeze=False)
    _image_axis(axes[0, 0], _rgb(result.input), "input")
    axes[1, 0].axis("off")
    lo, hi = _shared_range([r.anomaly for r in result.runs.values()])
    shown = None
    for k, mode in enumerate(modes, start=1):
        run = result.runs[mode]
        _image_axis(axes[0, k], _rgb(run.edited), f"{mode}: edit")
        shown = _image_axis(axes[1, k], run.anomaly, f"map, mean {run.anomaly.mean():.3f}",
                            cmap=CMAP, vmin=lo, vmax=hi)
    fig.colorbar(shown, ax=list(axes[1, 1:]), shrink=0.9, label="anomaly, shared scale")
    fig.suptitle(f"Guidance modes in lockstep (seed {result.seed})")
    return _save(fig, path)


def divergence_figure(divergence: dict, path) -> Path:
    """Per-step RMS distance of every pair of modes: x_t (left) and mu0(x_t) (right)."""
    fig = Figure(layout="constrained", figsize=(10, 3.6))
    axes = fig.subplots(1, 2)
    steps = divergence["steps"]
    for key, ax in zip(("x_t", "mu0"), axes):
        for pair, curves in divergence["pairs"].items():
            ax.plot(steps, curves[key], label=pair)
        ax.set_xlabel("reverse step")
        ax.set_ylabel("RMS difference ([-1, 1] units)")
        ax.set_title(f"{'x_t' if key == 'x_t' else 'mu0(x_t)'}: distance between modes")
        ax.grid(alpha=0.3)
    if divergence["pairs"]:
        axes[0].legend(fontsize=8)
    return _save(fig, path)


def anytime_figure(result, path, per_row: int = 5) -> Path:
    """Pairs of rows, ``per_row`` points each: the image each map came from (mu0 after n steps,
    the final edit last) above its map; all maps on one shared colour scale."""
    k = len(result.maps)
    cols = min(k, per_row)
    groups = (k + cols - 1) // cols
    fig = Figure(layout="constrained", figsize=(2.4 * cols + 1, 4.4 * groups))
    axes = fig.subplots(2 * groups, cols, squeeze=False)
    lo, hi = _shared_range(result.maps)
    shown = None
    for ax in axes.ravel():
        ax.axis("off")
    for i in range(k):
        row, col = 2 * (i // cols), i % cols
        last = i == k - 1
        label = "final edit" if last else f"mu0 after {result.steps_done[i]} steps"
        axes[row, col].axis("on")
        axes[row + 1, col].axis("on")
        _image_axis(axes[row, col], _rgb(result.previews[i]), label)
        title = f"map after {result.steps_done[i]}" + (" (final)" if last else "")
        shown = _image_axis(axes[row + 1, col], result.maps[i], title, cmap=CMAP, vmin=lo, vmax=hi)
    fig.colorbar(shown, ax=axes.ravel().tolist(), shrink=0.6, label="anomaly, shared scale")
    scoring = "each scored like the final map"
    fig.suptitle(f"Anytime maps ({scoring})")
    return _save(fig, path)


def sweep_figure(result, path) -> Path:
    """A grid: rows = strengths, columns = t_starts; each cell its edit and its map (shared scale)."""
    rows, cols = len(result.strengths), len(result.t_starts)
    fig = Figure(layout="constrained", figsize=(2.3 * 2 * cols + 1, 2.2 * rows + 0.6))
    axes = fig.subplots(rows, 2 * cols, squeeze=False)
    lo, hi = _shared_range([c.anomaly for c in result.cells])
    shown = None
    for r, strength in enumerate(result.strengths):
        for c, t in enumerate(result.t_starts):
            cell = result.cell(strength, t)
            start = "noise" if t is None else f"t={t}"
            _image_axis(axes[r, 2 * c], _rgb(cell.edited), f"s={strength:g}, {start}")
            title = f"AP {cell.stats['ap']:.3f}" if "ap" in cell.stats else f"mean {cell.anomaly.mean():.3f}"
            shown = _image_axis(axes[r, 2 * c + 1], cell.anomaly, title, cmap=CMAP, vmin=lo, vmax=hi)
    fig.colorbar(shown, ax=axes.ravel().tolist(), shrink=0.6, label="anomaly, shared scale")
    fig.suptitle(f"Strength (rows) x start (columns), seed {result.seed}")
    return _save(fig, path)
