"""The 2-D Gaussian-mixture experiment: every guidance mode against the exact guided target.

The prior is a mixture (:mod:`anomsynth.diffusion.mixture2d`), its exact denoiser runs in the
library's sampler (:func:`anomsynth.diffusion.sampler.guided_steps`, the code an image edit
runs), and each mode's samples are compared with the exact target p(x0) exp(-lam ||x0 - y||^2):

* ``mean`` and ``cov`` with normal-theory 95 % half-widths (from the samples' own spread);
* ``component_mass``: the mean posterior p(k | x) under the target mixture; for exact target
  samples its expectation is the target's weight of component k, so the two read side by side;
* ``outside_target``: the share of samples outside every target component's 99.9 % ellipse
  (at most 0.1 % for exact target samples): samples dragged off the data, which the masses,
  assigning every point to its nearest component, do not show;
* ``distance``: the sliced Wasserstein-1 distance to the exact target (the mean over
  :data:`DIRECTIONS` directions of the 1-D W1 between the projected samples and the target's
  exact projected quantiles), with a bootstrap 95 % half-width; ``floor`` is the same statistic
  of an exact target sample of the same size (what sampling noise alone scores).

Used by ``python -m anomsynth toy2d``, the app's 2-D teaching tab and docs/teaching.md.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from scipy.special import gammaincinv

from anomsynth.diffusion.edit_config import SamplerConfig
from anomsynth.diffusion.guidance import GUIDANCE_MODES
from anomsynth.diffusion.mixture2d import GaussianMixture, mixture_denoiser, projected_quantiles
from anomsynth.diffusion.noise_schedule import NoiseSchedule
from anomsynth.diffusion.sampler import guided_steps, timestep_indices
from anomsynth.diffusion.toy import G_BOUND, first_divergence
from anomsynth.errors import AnomsynthError

MODES = ("ideal", "reverse", "reverse-approx", "forward", "mismatched", "none")
DIRECTIONS = 16  # projections of the sliced distance
BOOTSTRAP = 50  # resamples of its interval
Z95 = 1.959964

PRESETS = {  # name -> (components, y, lam, what to look for)
    "two modes, y between": (
        [{"weight": 0.6, "mean": [-1.0, 0.0], "cov": [[0.06, 0.0], [0.0, 0.06]]},
         {"weight": 0.4, "mean": [1.0, 0.0], "cov": [[0.06, 0.0], [0.0, 0.06]]}],
        [0.2, 0.4], 2.0,
        "y sits a little nearer the lighter mode: the exact target moves mass towards it; which modes follow?"),
    "three modes, elongated": (
        [{"weight": 0.4, "mean": [-1.0, -0.6], "cov": [[0.12, 0.07], [0.07, 0.08]]},
         {"weight": 0.35, "mean": [1.0, -0.4], "cov": [[0.05, -0.03], [-0.03, 0.1]]},
         {"weight": 0.25, "mean": [0.0, 1.0], "cov": [[0.2, 0.0], [0.0, 0.03]]}],
        [0.5, 0.4], 3.0, "correlated components: the target tilts each one towards y"),
    "y off the data": (
        [{"weight": 0.5, "mean": [-1.0, 0.0], "cov": [[0.05, 0.0], [0.0, 0.05]]},
         {"weight": 0.5, "mean": [1.0, 0.0], "cov": [[0.05, 0.0], [0.0, 0.05]]}],
        [0.0, 1.5], 2.0, "no mode near y: the exact target stays on the data; which guidance drags samples off it?"),
    "one Gaussian (the 1-D tab in 2-D)": (
        [{"weight": 1.0, "mean": [0.5, 0.5], "cov": [[0.09, 0.0], [0.0, 0.09]]}],
        [-0.5, -0.5], 2.0, "one component: each axis is the 1-D toy"),
}
DEFAULT_PRESET = "two modes, y between"


def parse_components(text: str) -> list[dict]:
    """The mixture JSON (text) -> a list of components, or a one-line AnomsynthError."""
    try:
        components = json.loads(text)
    except (json.JSONDecodeError, TypeError) as error:
        raise AnomsynthError(f"the mixture is not valid JSON ({error})") from None
    GaussianMixture.from_components(components)  # checks it
    return components


@dataclass(frozen=True)
class Toy2DExperiment:
    """A mixture prior (``components``: [{"weight", "mean", "cov"}, ...]), the input y, r =
    exp(-lam ||x0 - y||^2) and the sampler settings (SamplerConfig's; steps None: DDIM 50, DDPM
    every timestep). ``paths``: how many samples' x_t and mu0(x_t) are kept for every step."""

    components: list
    input: list
    lam: float = 2.0
    modes: tuple = MODES
    samples: int = 1000
    seed: int = 0
    sampler: str = "ddim"
    steps: int | None = None
    eta: float = 0.0
    evaluate_at: str = "x_t"
    schedule: str = "linear"
    timesteps: int = 1000
    paths: int = 0

    def check(self) -> GaussianMixture:
        mixture = GaussianMixture.from_components(self.components)
        y = list(self.input)
        if len(y) != mixture.dims or not all(math.isfinite(float(v)) for v in y):
            raise AnomsynthError(f"the input y needs {mixture.dims} finite numbers, got {y}")
        if not (math.isfinite(float(self.lam)) and self.lam >= 0):
            raise AnomsynthError(f"lam must be a finite number >= 0, got {self.lam}")
        if not 10 <= int(self.samples) <= 100_000:
            raise AnomsynthError(f"samples must be between 10 and 100000, got {self.samples}")
        unknown = [m for m in self.modes if m not in GUIDANCE_MODES]
        if unknown or not self.modes:
            raise AnomsynthError(f"unknown guidance modes {unknown}; choose from {', '.join(MODES)}")
        return mixture


@dataclass
class ModeRun:
    """One mode's run: final ``samples`` (N, D); per step ``t`` and ``grad`` (mean ||g||);
    ``diverged`` (step, t) or None; ``x_t`` (S + 1, P, D: the last row is the result) and ``mu0``
    (S, P, D) of the first P samples when paths were kept."""

    mode: str
    samples: np.ndarray
    t: np.ndarray
    grad: np.ndarray
    diverged: tuple[int, int] | None
    x_t: np.ndarray | None = None
    mu0: np.ndarray | None = None


@dataclass
class Toy2DResult:
    experiment: Toy2DExperiment
    prior: GaussianMixture
    target: GaussianMixture
    runs: dict[str, ModeRun]
    stats: dict[str, dict]
    floor: dict = field(default_factory=dict)


def sample_mode(denoiser, y: torch.Tensor, mode: str, experiment: Toy2DExperiment) -> ModeRun:
    """Run the library's sampler with one guidance mode; stop at the first diverging step."""
    config = SamplerConfig(guidance=mode, lam=float(experiment.lam), sampler=experiment.sampler,
                           steps=experiment.steps, eta=experiment.eta, evaluate_at=experiment.evaluate_at)
    x_input = y.expand(int(experiment.samples), -1).contiguous()
    t, grad, xs, mus = [], [], [], []
    keep = int(experiment.paths)
    last, diverged = x_input, None
    steps = guided_steps(denoiser, x_input, config, int(experiment.seed))
    while True:
        try:
            record = next(steps)
        except StopIteration:
            break
        except AnomsynthError as error:  # the sampler's NaN/inf check
            if "NaN/inf" not in str(error):
                raise
            indices = timestep_indices(denoiser.schedule.timesteps - 1, config.resolved_steps)
            diverged = (len(t) + 1, indices[len(t)] + 1)
            break
        t.append(record.t)
        grad.append(float(record.grad_norm.double().mean()))
        if keep:
            xs.append(record.x_t[:keep].numpy().astype(np.float32))
            mus.append(record.x0_hat[:keep].numpy().astype(np.float32))
        last = record.x_next
        if not math.isfinite(grad[-1]) or abs(grad[-1]) > G_BOUND:
            break
    samples = last.double().numpy()
    diverged = diverged or first_divergence(t, grad, samples)
    if keep:
        xs.append(last[:keep].numpy().astype(np.float32))
    return ModeRun(mode, samples, np.array(t), np.array(grad), diverged,
                   np.stack(xs) if keep else None, np.stack(mus) if keep and mus else None)


def directions(dims: int, count: int = DIRECTIONS) -> torch.Tensor:
    """Unit directions (count, dims): evenly spaced angles over a half-turn in 2-D, seeded
    Gaussian directions otherwise."""
    if dims == 1:
        return torch.ones(1, 1, dtype=torch.float64)
    if dims == 2:
        angle = torch.arange(count, dtype=torch.float64) * math.pi / count
        return torch.stack([angle.cos(), angle.sin()], dim=1)
    u = torch.randn(count, dims, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    return u / u.norm(dim=1, keepdim=True)


def sliced_distance(samples: torch.Tensor, target: GaussianMixture, seed: int = 0,
                    quantiles: torch.Tensor | None = None) -> tuple[float, float]:
    """Sliced W1 between samples (N, D) and the exact target, and its bootstrap 95 % half-width;
    ``quantiles`` (L, N): the target's projected quantiles, when already computed.

    A resample's sorted projections are the sorted projections taken at the resample's sorted
    indices, so each resample sorts N integers once, not N values per direction."""
    u = directions(target.dims)
    n = samples.shape[0]
    quantiles = projected_quantiles(target, u, n) if quantiles is None else quantiles  # (L, N)
    ordered = (samples @ u.T).T.sort(dim=-1).values  # (L, N)
    distance = float((ordered - quantiles).abs().mean())
    generator = torch.Generator().manual_seed(seed)
    picks = torch.randint(n, (BOOTSTRAP, n), generator=generator).sort(dim=-1).values  # (B, N)
    resampled = ordered[:, picks].transpose(0, 1)  # (B, L, N), each row sorted
    spread = float((resampled - quantiles).abs().mean(dim=(-2, -1)).std())
    return distance, Z95 * spread


OUTSIDE_LEVEL = 0.999  # the target's ellipses that "outside" is measured against


def outside_share(samples: torch.Tensor, target: GaussianMixture) -> torch.Tensor:
    """Per sample (N,): 1.0 where it lies outside every target component's 99.9 % ellipse
    (squared Mahalanobis distance past the chi-square quantile), else 0.0. An exact target
    sample is outside with probability at most 0.1 %: it lies inside its own component's."""
    x = torch.as_tensor(samples, dtype=torch.float64)
    diff = x[:, None, :] - target.means  # (N, K, D)
    solved = torch.linalg.solve(target.covs.expand(x.shape[0], *target.covs.shape), diff)
    radius = 2.0 * float(gammaincinv(target.dims / 2.0, OUTSIDE_LEVEL))  # the chi-square quantile, D dof
    return ((diff * solved).sum(-1).min(dim=1).values > radius).double()


def summarise(samples: np.ndarray, target: GaussianMixture, seed: int = 0, quantiles=None) -> dict:
    """Mean, covariance, component masses, the share outside the target's 99.9 % ellipses and the
    distance to the target, each with a 95 % half-width."""
    x = torch.as_tensor(samples, dtype=torch.float64)
    n = x.shape[0]
    mean = x.mean(0)
    centred = x - mean
    products = centred[:, :, None] * centred[:, None, :]  # (N, D, D)
    cov = products.sum(0) / (n - 1)
    resp = target.responsibilities(x)
    outside = outside_share(x, target)
    distance, distance_ci = sliced_distance(x, target, seed, quantiles)
    return {"mean": mean.tolist(), "mean_ci95": (Z95 * x.std(0) / math.sqrt(n)).tolist(),
            "cov": cov.tolist(), "cov_ci95": (Z95 * products.std(0) / math.sqrt(n)).tolist(),
            "component_mass": resp.mean(0).tolist(), "component_mass_ci95": (Z95 * resp.std(0) / math.sqrt(n)).tolist(),
            "outside_target": float(outside.mean()), "outside_target_ci95": float(Z95 * outside.std() / math.sqrt(n)),
            "distance": distance, "distance_ci95": distance_ci}


def run_toy2d(experiment: Toy2DExperiment, on_mode=None) -> Toy2DResult:
    """Every mode of ``experiment`` with the same noise (seed), summarised against the exact target.
    ``on_mode(mode)`` is called before each mode runs."""
    prior = experiment.check()
    schedule = NoiseSchedule.named(experiment.schedule, int(experiment.timesteps))
    denoiser = mixture_denoiser(prior, schedule)
    target = prior.guided(experiment.input, experiment.lam)
    y = torch.tensor([list(map(float, experiment.input))], dtype=torch.float32)
    runs, stats = {}, {}
    quantiles = projected_quantiles(target, directions(target.dims), int(experiment.samples))
    with torch.no_grad(), np.errstate(all="ignore"):
        for mode in experiment.modes:
            if on_mode is not None:
                on_mode(mode)
            run = sample_mode(denoiser, y, mode, experiment)
            runs[mode] = run
            stats[mode] = ({"diverged": {"step": run.diverged[0], "t": run.diverged[1]}} if run.diverged
                           else {"diverged": None, **summarise(run.samples, target, experiment.seed, quantiles)})
    exact = target.sample(int(experiment.samples), torch.Generator().manual_seed(int(experiment.seed) + 1))
    floor, floor_ci = sliced_distance(exact, target, experiment.seed, quantiles)
    floor_outside = float(outside_share(exact, target).mean())
    return Toy2DResult(experiment, prior, target, runs, stats,
                       {"distance": floor, "distance_ci95": floor_ci, "outside_target": floor_outside})


def report(result: Toy2DResult) -> dict:
    """The JSON of a run: the settings, the exact ``target`` (components, mean, cov) and per mode
    the samples' ``mean``, ``cov``, ``component_mass``, ``outside_target`` and ``distance`` (with 95 %
    half-widths)."""
    e = result.experiment
    steps = next((len(r.t) for r in result.runs.values() if r.diverged is None), None)
    return {
        "prior": result.prior.to_components(), "input": list(map(float, e.input)), "lam": float(e.lam),
        "sampler": e.sampler, "steps": steps, "evaluate_at": e.evaluate_at, "samples": int(e.samples),
        "seed": int(e.seed),
        "target": {"components": result.target.to_components(), "mean": result.target.mean().tolist(),
                   "cov": result.target.cov().tolist()},
        "distance_floor": result.floor,
        "modes": result.stats,
    }


def write_recording(result: Toy2DResult, path: str | Path) -> Path:
    """A Rerun recording (``.rrd``) of the kept paths: per mode and step, ``<mode>/x_t`` and
    ``<mode>/mu0`` as 2-D points and ``<mode>/guidance_norm`` as a scalar, on the ``step`` and ``t``
    timelines; the exact target's means and ``input`` y as static points."""
    import rerun as rr
    import rerun.blueprint as rrb

    path = Path(path)
    if path.suffix != ".rrd":
        raise AnomsynthError(f"a Rerun recording file must end in .rrd, got {path.name}")
    if any(run.x_t is None for run in result.runs.values()):
        raise AnomsynthError("no paths were kept: run with paths > 0 to record")
    path.parent.mkdir(parents=True, exist_ok=True)
    stream = rr.RecordingStream("anomsynth-toy2d", make_default=False, make_thread_default=False)
    stream.save(str(path))
    views = [rrb.Spatial2DView(origin="/", contents=[f"+ /{mode}/**", "+ /target/**", "+ /input"], name=mode)
             for mode in result.runs]
    stream.send_blueprint(rrb.Blueprint(rrb.Grid(*views), rrb.TimePanel(timeline="step", state="expanded"),
                                        auto_views=False))
    stream.log("target/means", rr.Points2D(result.target.means.numpy(), radii=0.03, colors=[214, 39, 40]),
               static=True)
    stream.log("input", rr.Points2D([list(map(float, result.experiment.input))], radii=0.05, colors=[44, 160, 44]),
               static=True)
    for mode, run in result.runs.items():
        for step in range(len(run.t)):
            stream.set_time("step", sequence=step)
            stream.set_time("t", sequence=int(run.t[step]))
            stream.log(f"{mode}/x_t", rr.Points2D(run.x_t[step], radii=0.01, colors=[120, 120, 120]))
            stream.log(f"{mode}/mu0", rr.Points2D(run.mu0[step], radii=0.015, colors=[31, 119, 180]))
            stream.log(f"{mode}/guidance_norm", rr.Scalars(float(min(run.grad[step], G_BOUND))))
        stream.set_time("step", sequence=len(run.t))
        stream.set_time("t", sequence=0)
        stream.log(f"{mode}/x_t", rr.Points2D(run.x_t[-1], radii=0.01, colors=[120, 120, 120]))
    stream.flush()
    stream.disconnect()
    return path
