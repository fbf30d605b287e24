"""The 2-D teaching tab's figures and table: every guidance mode on a Gaussian-mixture prior.

:func:`mixture_comparison` runs :func:`anomsynth.diffusion.toy2d.run_toy2d` (the library's
sampler with the mixture's exact denoiser) and draws each mode's samples over the exact target's
density contours, the mass each mode puts on each component against the target's, and a table
of means, component masses, the share outside the target's 99.9 % ellipses and distances with
their 95 % intervals. :func:`trajectory_figure`
draws one step of the kept paths (x_t and mu0(x_t)) for the step scrubber, from the state the
comparison returns, without sampling again.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from anomsynth.diffusion.mixture2d import GaussianMixture
from anomsynth.diffusion.noise_schedule import NoiseSchedule
from anomsynth.diffusion.toy2d import MODES, Toy2DExperiment, parse_components, run_toy2d
from anomsynth.errors import AnomsynthError
from anomsynth.ui.teaching import COLOURS

PATHS = 100  # samples per mode whose steps the scrubber shows
TRACES = 25  # of those, drawn as faint lines from x_T
GRID = 90  # contour grid per side


def _check(lam, y, sampler, steps, samples) -> None:
    for name, value in (("λ", lam), ("y₁", y[0]), ("y₂", y[1]), ("steps", steps), ("samples", samples)):
        if value is None or not np.isfinite(float(value)):
            raise AnomsynthError(f"{name} must be a finite number, got {value}")
    if float(lam) < 0:
        raise AnomsynthError(f"λ must be >= 0, got {lam}")
    if not 100 <= int(samples) <= 20_000:
        raise AnomsynthError(f"samples must be between 100 and 20000, got {samples}")
    if not 1 <= int(steps) <= 1000:
        raise AnomsynthError(f"steps must be between 1 and 1000, got {steps}")
    if sampler not in ("ddim", "ddpm"):
        raise AnomsynthError(f"the sampler must be ddim or ddpm, got {sampler!r}")


def view_box(prior: GaussianMixture, target: GaussianMixture, y) -> tuple[float, float, float, float]:
    """A square (x0, x1, y0, y1) holding 3 std of every component of the prior and target, and y."""
    points = [np.asarray(y, dtype=float)]
    for mixture in (prior, target):
        std = mixture.covs.diagonal(dim1=1, dim2=2).sqrt().numpy()
        points += [mixture.means.numpy() - 3 * std, mixture.means.numpy() + 3 * std]
    points = np.vstack(points)
    lo, hi = points.min(0), points.max(0)
    centre, half = (lo + hi) / 2, 0.55 * float(max(hi - lo))
    return centre[0] - half, centre[0] + half, centre[1] - half, centre[1] + half


def density_grid(mixture: GaussianMixture, box, n: int = GRID) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(X, Y, density) on an n x n grid over ``box``."""
    gx, gy = np.meshgrid(np.linspace(box[0], box[1], n), np.linspace(box[2], box[3], n))
    points = torch.from_numpy(np.stack([gx.ravel(), gy.ravel()], 1))
    return gx, gy, mixture.log_pdf(points).exp().numpy().reshape(n, n)


def _contours(ax, grid, colour, **kw) -> None:
    gx, gy, dens = grid
    top = float(dens.max())
    if top > 0:
        ax.contour(gx, gy, dens, levels=top * np.array([0.05, 0.25, 0.6]), colors=colour, **kw)


def _mode_axes(fig, modes, columns: int, extra: float, top: float) -> tuple[dict, object]:
    """One square panel per mode on a 2 x ``columns`` grid (shared axes, tick labels on the outer
    ones only), and a last column of width ``extra`` (0: none): ``(axes by mode, the grid spec)``.
    Fixed margins: no layout engine, which would cost more than the drawing."""
    from matplotlib.ticker import MaxNLocator

    ratios = [1] * columns + ([extra] if extra else [])
    grid = fig.add_gridspec(2, len(ratios), width_ratios=ratios, left=0.035, right=0.99, bottom=0.05, top=top,
                            wspace=0.18 if extra else 0.1, hspace=0.2)
    axes, first = {}, None
    for n, mode in enumerate(modes):
        row, column = divmod(n, columns)
        ax = fig.add_subplot(grid[row, column], sharex=first, sharey=first)
        first = first or ax
        ax.set_aspect("equal", adjustable="box")
        ax.tick_params(labelsize=7, labelleft=column == 0, labelbottom=row == 1)
        ax.xaxis.set_major_locator(MaxNLocator(4))
        ax.yaxis.set_major_locator(MaxNLocator(4))
        axes[mode] = ax
    return axes, grid


def _label(mode: str, stats: dict, run) -> str:
    if stats["diverged"]:
        return f"{mode}: diverged at step {stats['diverged']['step']} (t = {stats['diverged']['t']})"
    return f"{mode}: d = {stats['distance']:.3f} ± {stats['distance_ci95']:.3f}"


def samples_figure(result, box, target_grid, prior_grid):
    """Each mode's samples over the exact target (red contours; prior dashed grey; y green), and
    per component the mass of each mode against the target's."""
    from matplotlib.figure import Figure

    modes = list(result.runs)
    fig = Figure(figsize=(12.5, 6.2), dpi=72)
    columns = math.ceil(len(modes) / 2)
    axes, grid = _mode_axes(fig, modes, columns, extra=1.25, top=0.9)
    axes["mass"] = fig.add_subplot(grid[:, -1])
    y = result.experiment.input
    for mode in modes:
        ax, run, stats = axes[mode], result.runs[mode], result.stats[mode]
        _contours(ax, prior_grid, "0.55", linestyles="dashed", linewidths=0.8)
        _contours(ax, target_grid, "#d62728", linewidths=1.3)
        if not stats["diverged"]:
            points = run.samples[:2000]
            ax.scatter(points[:, 0], points[:, 1], s=3, color=COLOURS.get(mode, "k"), alpha=0.35, linewidths=0)
            inside = ((run.samples[:, 0] >= box[0]) & (run.samples[:, 0] <= box[1]) & (run.samples[:, 1] >= box[2])
                      & (run.samples[:, 1] <= box[3]))
            if inside.mean() < 0.995:
                ax.text(0.02, 0.02, f"{100 * (1 - inside.mean()):.0f}% outside the view", transform=ax.transAxes,
                        fontsize=8, color="#b00")
        ax.plot([y[0]], [y[1]], marker="*", ms=11, color="#2ca02c", mec="k", mew=0.6)
        ax.set_xlim(box[0], box[1])
        ax.set_ylim(box[2], box[3])
        ax.set_title(_label(mode, stats, run), fontsize=9, color="#b00" if stats["diverged"] else "black")
    _mass_axis(axes["mass"], result)
    fig.suptitle(f"λ = {float(result.experiment.lam):g}, {result.experiment.sampler.upper()} "
                 f"{_steps(result)} steps, {result.experiment.samples} samples per mode — red: exact target, "
                 "grey dashed: prior, ★: input y; d: sliced W1 to the target "
                 f"(an exact sample scores {result.floor['distance']:.3f} ± {result.floor['distance_ci95']:.3f})",
                 fontsize=9)
    return fig


def clickable_picture(fig) -> tuple[np.ndarray, list[dict]]:
    """The figure drawn as an ``(H, W, 3)`` uint8 picture, and where its mode panels are in it:
    one dict per panel that shares the first panel's axes, ``{"pixels": (left, top, right,
    bottom)}`` (picture pixels, origin top left) and ``"limits": (x0, x1, y0, y1)`` (data)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    canvas.draw()  # applies the panels' equal aspect: their boxes are final only now
    picture = np.asarray(canvas.buffer_rgba())[..., :3].copy()
    height = picture.shape[0]
    first = fig.axes[0]
    panels = []
    for ax in fig.axes:
        if not first.get_shared_x_axes().joined(first, ax):
            continue  # the mass chart
        box = ax.get_window_extent()
        panels.append({"pixels": (float(box.x0), height - float(box.y1), float(box.x1), height - float(box.y0)),
                       "limits": (*ax.get_xlim(), *ax.get_ylim())})
    return picture, panels


def data_point(panels: list[dict], x: float, y: float) -> tuple[float, float] | None:
    """The data coordinates of picture pixel ``(x, y)`` (origin top left) in the panel it falls
    in (:func:`clickable_picture`), or None outside every panel."""
    for panel in panels:
        left, top, right, bottom = panel["pixels"]
        if left <= x <= right and top <= y <= bottom:
            x0, x1, y0, y1 = panel["limits"]
            return (x0 + (x - left) / (right - left) * (x1 - x0),
                    y0 + (bottom - y) / (bottom - top) * (y1 - y0))
    return None


def _steps(result) -> int:
    return max(len(run.t) for run in result.runs.values())


def _mass_axis(ax, result) -> None:
    """Grouped bars: per component, the target's weight and each mode's mass (95 % intervals)."""
    k = len(result.target.weights)
    modes = [m for m in result.runs if not result.stats[m]["diverged"]]
    width = 0.8 / (len(modes) + 1)
    positions = np.arange(k)
    ax.bar(positions, result.target.weights.numpy(), width, color="#d62728", alpha=0.25, edgecolor="#d62728",
           label="exact target")
    for n, mode in enumerate(modes, 1):
        stats = result.stats[mode]
        ax.bar(positions + n * width, stats["component_mass"], width, yerr=stats["component_mass_ci95"],
               color=COLOURS.get(mode, "k"), label=mode, error_kw={"lw": 0.8})
    ax.set_xticks(positions + 0.4 - width / 2, [f"component {i + 1}" for i in range(k)], fontsize=8)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("mass on the component (posterior under the target)", fontsize=8)
    ax.set_title("where each mode puts its samples", fontsize=9)
    ax.legend(fontsize=7, frameon=False)


def table(result) -> str:
    """Markdown: the exact target, then per mode mean, component masses and distance, each ± 95 %."""
    k = len(result.target.weights)

    def masses(values, ci=None) -> str:
        return " / ".join(f"{v:.2f}" + (f" ± {c:.2f}" if ci is not None else "") for v, c in
                          zip(values, ci if ci is not None else values))

    target_mean = result.target.mean().tolist()
    rows = [f"| | mean (95 % CI) | mass on components 1…{k} | outside the target's 99.9 % ellipses "
            "| sliced W1 to the target |", "|---|---|---|---:|---:|",
            f"| **exact target** | **({target_mean[0]:.3f}, {target_mean[1]:.3f})** | "
            f"**{masses(result.target.weights.tolist())}** | ≤ 0.1 % | 0 |",
            f"| an exact sample of this size | | | {100 * result.floor['outside_target']:.1f} % | "
            f"{result.floor['distance']:.3f} ± "
            f"{result.floor['distance_ci95']:.3f} |"]
    for mode, stats in result.stats.items():
        if stats["diverged"]:
            d = stats["diverged"]
            rows.append(f"| {mode} | **diverged** at step {d['step']} (t = {d['t']}): mean ‖g‖ past 1e+06 "
                        "or not finite | | | |")
            continue
        mean, ci = stats["mean"], stats["mean_ci95"]
        rows.append(f"| {mode} | ({mean[0]:.3f} ± {ci[0]:.3f}, {mean[1]:.3f} ± {ci[1]:.3f}) | "
                    f"{masses(stats['component_mass'], stats['component_mass_ci95'])} | "
                    f"{100 * stats['outside_target']:.1f} ± {100 * stats['outside_target_ci95']:.1f} % | "
                    f"{stats['distance']:.3f} ± {stats['distance_ci95']:.3f} |")
    return "\n".join(rows)


def mixture_comparison(components_json: str, y1: float, y2: float, lam: float = 2.0, sampler: str = "ddim",
                       steps: int = 50, samples: int = 500, seed: int = 0, paths: int = PATHS):
    """Every mode with the same noise -> ``(Figure, markdown table, state)``; ``state`` holds the
    result and what :func:`trajectory_figure` needs."""
    _check(lam, (y1, y2), sampler, steps, samples)
    components = parse_components(components_json)
    if any(len(c["mean"]) != 2 for c in components):
        raise AnomsynthError("this tab draws 2-D mixtures: every mean needs 2 numbers")
    experiment = Toy2DExperiment(components, [float(y1), float(y2)], float(lam), MODES, int(samples), int(seed),
                                 str(sampler), int(steps), paths=int(paths))
    result = run_toy2d(experiment)
    box = view_box(result.prior, result.target, experiment.input)
    target_grid, prior_grid = density_grid(result.target, box), density_grid(result.prior, box)
    fig = samples_figure(result, box, target_grid, prior_grid)
    state = {"result": result, "box": box, "target_grid": target_grid}
    return fig, table(result), state


def trajectory_figure(state: dict, step: int):
    """Step ``step`` (0: x_T; the last: the result) of every mode's kept paths: x_t (grey), mu0(x_t)
    (the mode's colour) and faint lines of x from x_T, over the target (red) and the noisy prior
    marginal at that t (blue)."""
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure

    result, box = state["result"], state["box"]
    modes = list(result.runs)
    columns = math.ceil(len(modes) / 2)
    fig = Figure(figsize=(8.6, 5.8), dpi=72)
    panels, _ = _mode_axes(fig, modes, columns, extra=0.0, top=0.9)
    axes = [panels[m] for m in modes]
    schedule = NoiseSchedule.named(result.experiment.schedule, result.experiment.timesteps)
    total = _steps(result)
    step = int(min(max(step, 0), total))
    y = result.experiment.input
    noisy_grids = {}  # t -> the noisy prior's grid (every mode shares the noise levels)
    for ax, mode in zip(axes, modes):
        run = result.runs[mode]
        s = min(step, len(run.t))
        t = int(run.t[s]) if s < len(run.t) else 0
        if t > 0:
            if t not in noisy_grids:
                noisy_grids[t] = density_grid(result.prior.noisy(float(schedule.alpha_bar[t - 1])), box, 50)
            _contours(ax, noisy_grids[t], "#1f77b4", linewidths=0.7, alpha=0.7)
        _contours(ax, state["target_grid"], "#d62728", linewidths=1.1)
        if run.x_t is not None:
            lines = np.nan_to_num(run.x_t[:s + 1, :TRACES], nan=0.0, posinf=1e6, neginf=-1e6)  # (s + 1, P, 2)
            ax.add_collection(LineCollection(lines.transpose(1, 0, 2), colors="0.6", linewidths=0.5, alpha=0.6),
                              autolim=False)
            ax.scatter(run.x_t[s, :, 0], run.x_t[s, :, 1], s=6, color="0.35", alpha=0.6, linewidths=0,
                       label="x_t")
            if s < len(run.t):
                ax.scatter(run.mu0[s, :, 0], run.mu0[s, :, 1], s=7, color=COLOURS.get(mode, "k"), alpha=0.8,
                           linewidths=0, label="mu0(x_t)")
        ax.plot([y[0]], [y[1]], marker="*", ms=10, color="#2ca02c", mec="k", mew=0.6)
        ax.set_xlim(box[0], box[1])
        ax.set_ylim(box[2], box[3])
        where = "the result x_0" if s >= len(run.t) else f"step {s + 1}/{len(run.t)}, t = {t}"
        note = f" — diverged at step {run.diverged[0]}" if run.diverged else ""
        ax.set_title(f"{mode}: {where}{note}", fontsize=9, color="#b00" if run.diverged else "black")
    axes[0].legend(fontsize=7, loc="upper left", frameon=False)
    fig.suptitle(f"paths of {run.x_t.shape[1] if run.x_t is not None else 0} samples per mode: x_t grey, "
                 "mu0(x_t) in the mode's colour; blue: the noisy prior at t, red: the exact target", fontsize=9)
    return fig


LESSON = """**A lesson in five experiments** (docs/teaching.md has it with figures)
1. **y between two modes** (preset *two modes, y between*). The exact target keeps both modes and
   reweights them. Which guidance keeps both? `reverse` evaluates r at mu0(x_t), early on a
   blurry point between the modes that no sample is near; pulling it to y decides the mode for
   every sample at once. `ideal` weighs each mode by how well its samples can meet y.
2. **Raise λ** (5, 10, 15, 20). When do `forward` and `mismatched` diverge (the titles say at
   which step), and what does `reverse` do to the mass?
3. **reverse against reverse-approx** (preset *y off the data*). The Jacobian of mu0(x_t)
   (below 1 at every noisy step) is what keeps `reverse`'s steps in scale; without it the
   samples leave the data. And `reverse` itself: right mean, right masses, yet most of its
   samples sit between the modes (the table's *outside* column).
4. **Steps** (10, 50, 200; DDIM and DDPM). `ideal`'s distance falls to the exact sample's floor:
   the gap at few steps is the sampler's own error, not the guidance's.
5. **The image model.** An edit is this problem in 64×80×3 dimensions: the components are the
   kinds of content a region can have, y the test image; the mode an edit picks is what it
   restores, and samples dragged off the data towards y are an edit that keeps part of the
   anomaly (and a weaker anomaly map)."""


def write_paths_recording(result, folder) -> str:
    """The Rerun recording (``.rrd``) of the kept paths, in ``folder``; its path."""
    from pathlib import Path

    from anomsynth.diffusion.toy2d import write_recording

    return str(write_recording(result, Path(folder) / "toy2d-steps.rrd"))
