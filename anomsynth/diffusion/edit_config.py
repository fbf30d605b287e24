"""The sampler settings, declared once: :class:`EditConfig` and the valid combinations.

:class:`EditConfig` is the single source of every synthesis setting and its default; the CLI's
options (``cli/common.py``), the app's controls and :class:`~anomsynth.diffusion.toy.ToyExperiment`
are derived from its fields (each field's metadata carries its help text and choices).
:class:`SamplerConfig` is the same settings in the sampler's units (lam instead of strength),
made by :meth:`EditConfig.sampler_config`.

Steps, resolved per sampler when ``steps`` is None (:func:`resolve_steps`): an edit takes 8
evenly spaced DDIM steps -- for each of its 6 samples (seeds), whose maps are averaged: the
denoiser calls of one run of 50, chosen on validation scenes (docs/experiments/analysis-defaults.md) -- or DDPM every
timestep
from the start (T = 1000 for the built-in model). The sampler alone (:class:`SamplerConfig`, the
toy) takes 50 DDIM steps for None.

Which sampler x evaluation point x timestep spacing is allowed is the table
:data:`COMBINATIONS`; every guidance mode works with every allowed row (``ideal`` needs the
analytic model; ``none`` has no evaluation point, so any is accepted).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from anomsynth.diffusion.guidance import GUIDANCE_MODES, get_guidance, lam_from_strength
from anomsynth.errors import AnomsynthError

SAMPLERS = ("ddim", "ddpm")
EVALUATION_POINTS = ("x_t", "mean")
DEFAULT_STEPS = {"ddim": 50, "ddpm": None}  # the sampler's, for steps=None (None: every timestep)
# an edit's, for steps=None: 6 samples x 8 DDIM steps, the denoiser calls of one run of 50
# (docs/experiments/analysis-defaults.md)
DEFAULT_EDIT_STEPS = {"ddim": 8, "ddpm": None}
DEFAULT_SAMPLES = 6
MAX_SAMPLES = 64
# named points of the speed/quality frontier, chosen on validation scenes (docs/experiments/frontier.md):
# the settings each preset changes from EditConfig's defaults
EDIT_PRESETS = {"default": {}, "quality": {"samples": 24}}
PRESET_NOTES = {  # what each preset costs and buys, for help texts and labels (measured in that page)
    "default": "6 samples x 8 DDIM steps, under 10 s a 256x320 map on one CPU thread",
    "quality": "24 samples x 8 steps, about 3.7x the time, a little better on validation scenes",
}
MAX_STRENGTH = 1e9


@dataclass(frozen=True)
class Combination:
    """One allowed way to guide: sampler, evaluation point, timestep spacing, and the rule."""

    sampler: str
    evaluate_at: str
    spacing: str  # "any", or "every" (every timestep, no respacing)
    rule: str


COMBINATIONS = (
    Combination("ddim", "x_t", "any", "g at (x_i, i); score correction eps' = eps - sqrt(1 - a_i) g; DDIM step"),
    Combination("ddpm", "x_t", "any", "g at (x_i, i); score correction eps' = eps - sqrt(1 - a_i) g; DDPM step"),
    Combination("ddpm", "mean", "every", "the authors' rule: x_j = mu + Sigma g_j(mu) + sqrt(Sigma) z, g at (mu, j)"),
)
# Refused, and why (measured on the analytic model, docs/engine.md): with DDIM
# there is no transition variance to scale g_j(mu) by, and applying it at level i misses the
# target (0.189 against 0.235); with respaced DDPM the right scale is the true transition
# variance Sigma + c0^2 Var[x0 | x_i], which a neural denoiser does not give (0.300 against 0.235).


def valid_combinations() -> str:
    """The allowed rows of :data:`COMBINATIONS` in one line."""
    return "; ".join(f"evaluate_at={c.evaluate_at!r} with {c.sampler}"
                     + ("" if c.spacing == "any" else " over every timestep (steps unset)") for c in COMBINATIONS)


def check_combination(sampler: str, evaluate_at: str, every_timestep: bool) -> Combination:
    """The table row of this combination, or a one-line AnomsynthError naming the valid ones."""
    rows = [c for c in COMBINATIONS if c.sampler == sampler and c.evaluate_at == evaluate_at]
    for c in rows:
        if c.spacing == "any" or every_timestep:
            return c
    what = f"respaced {sampler} (fewer steps than timesteps)" if rows else sampler
    raise AnomsynthError(f"guidance at evaluate_at={evaluate_at!r} with {what} misses the target, so it is refused; "
                         f"valid: {valid_combinations()}")


def resolve_steps(sampler: str, steps: int | None, defaults: dict = DEFAULT_STEPS) -> int | None:
    """The number of reverse steps a run takes (None: every timestep); ``defaults`` per sampler
    for ``steps`` None (the sampler's :data:`DEFAULT_STEPS`, an edit's :data:`DEFAULT_EDIT_STEPS`)."""
    return defaults.get(sampler) if steps is None else steps


def check_t_start(t_start: int | None, timesteps: int) -> None:
    """A start t in paper units 1..T (None: pure noise), or a one-line AnomsynthError."""
    if t_start is not None and not 1 <= t_start <= timesteps:
        raise AnomsynthError(f"t_start must be between 1 and T = {timesteps}, got {t_start}")


def start_index(t_start: int | None, timesteps: int) -> int:
    """The 0-based timestep index a run starts at: ``t_start - 1`` for a start t in paper units
    1..T, ``T - 1`` (pure noise) for None. The one rule for the sampler and the inpainter."""
    return timesteps - 1 if t_start is None else int(t_start) - 1


def check_eta(eta: float) -> None:
    """DDIM eta in [0, 1], or a one-line AnomsynthError."""
    if not 0.0 <= eta <= 1.0:
        raise AnomsynthError(f"eta must be in [0, 1], got {eta}")


def check_samples(samples: int, name: str = "samples") -> None:
    """A number of samples (seeds) in 1..MAX_SAMPLES, or a one-line AnomsynthError naming ``name``."""
    if not 1 <= int(samples) <= MAX_SAMPLES:
        raise AnomsynthError(f"{name} must be between 1 and {MAX_SAMPLES}, got {samples}")


def setting(default, help: str, parse=None, choices=None):
    """A dataclass field carrying its CLI help, value parser and choices."""
    return field(default=default, metadata={"help": help, "parse": parse or type(default), "choices": choices})


def optional_int(text) -> int | None:
    return None if text is None or str(text).lower() == "none" else int(text)


def optional_float(text) -> float | None:
    return None if text is None or str(text).lower() == "none" else float(text)


@dataclass(frozen=True)
class EditConfig:
    """Settings of an edit (frozen: derive variants with ``dataclasses.replace``)."""

    guidance: str = setting("reverse", "guidance mode (see guidance.py)", str, tuple(GUIDANCE_MODES))
    strength: float = setting(
        3e3,
        "authors' scale: objective = -strength * mean squared difference in [-1, 1] "
        "(default chosen on validation scenes with t_start 600; the authors' figures: 1e4-3e4 "
        "from pure noise)",
        float,
    )
    sampler: str = setting("ddim", "reverse sampler", str, SAMPLERS)
    steps: int | None = setting(None, "reverse steps; None: 8 for DDIM (with 6 samples: chosen on validation scenes), "
                                      "every timestep for DDPM", optional_int)
    t_start: int | None = setting(600, "start from the input noised to this t (1..T); None: from pure noise at T "
                                       "(the paper); default 600, chosen on validation scenes", optional_int)
    eta: float = setting(0.0, "DDIM eta (0 deterministic, 1 DDPM-like)", float)
    evaluate_at: str = setting("x_t", "where g is evaluated: x_t (any sampler), or the step's mean (the authors; "
                                      "DDPM over every timestep only)", str, EVALUATION_POINTS)
    seed: int = setting(0, "seed of the first sample; sample k uses seed + k", int)
    samples: int = setting(
        DEFAULT_SAMPLES,
        "edits per image (seeds seed .. seed + N - 1, one sampler batch); the anomaly "
        "map is the mean of their maps (default 6 x 8 steps, the denoiser calls of "
        "1 x 50, chosen on validation scenes)",
        int,
    )
    robust_scale: float | None = setting(
        None,
        "None: the paper's squared difference; c > 0 ([-1, 1] units): a robust "
        "(Geman-McClure) similarity that stops pulling pixels differing from the "
        "input by much more than c",
        optional_float,
    )

    def validate(self) -> None:
        """Checks that need no model (the sampler checks the rest: t_start, the combination)."""
        get_guidance(self.guidance)
        if self.sampler not in SAMPLERS:
            raise AnomsynthError(f"unknown sampler {self.sampler!r}; choose one of {', '.join(SAMPLERS)}")
        if self.evaluate_at not in EVALUATION_POINTS:
            raise AnomsynthError(f"evaluate_at must be one of {', '.join(EVALUATION_POINTS)}, got {self.evaluate_at!r}")
        if not (0 <= float(self.strength) <= MAX_STRENGTH):
            raise AnomsynthError(f"strength must be between 0 and {MAX_STRENGTH:g}, got {self.strength}")
        if self.steps is not None and self.steps < 1:
            raise AnomsynthError(f"steps must be at least 1, got {self.steps}")
        check_samples(self.samples)
        check_eta(self.eta)
        if self.robust_scale is not None and not 0.0 < float(self.robust_scale) <= 10.0:
            raise AnomsynthError(f"robust_scale must be in (0, 10] or None, got {self.robust_scale}")

    @property
    def resolved_steps(self) -> int | None:
        return resolve_steps(self.sampler, self.steps, DEFAULT_EDIT_STEPS)

    def sampler_config(self, values_per_sample: int) -> SamplerConfig:
        """The same settings in the sampler's units: lam = strength / values per sample."""
        self.validate()
        return SamplerConfig(guidance=self.guidance, lam=lam_from_strength(self.strength, values_per_sample),
                             sampler=self.sampler, steps=self.resolved_steps, t_start=self.t_start, eta=self.eta,
                             evaluate_at=self.evaluate_at, robust_scale=self.robust_scale)

    @classmethod
    def preset(cls, name: str, **overrides) -> EditConfig:
        """A named point of the speed/quality frontier (:data:`EDIT_PRESETS`, :data:`PRESET_NOTES`);
        ``overrides`` win."""
        if name not in EDIT_PRESETS:
            raise AnomsynthError(f"unknown preset {name!r}; choose one of {', '.join(EDIT_PRESETS)}")
        return cls(**{**EDIT_PRESETS[name], **overrides})

    def to_dict(self) -> dict:
        """JSON-able field values."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> EditConfig:
        """Inverse of :meth:`to_dict`; values may be strings (parsed as the CLI parses them)."""
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - set(fields))
        if unknown:
            raise AnomsynthError(f"unknown edit setting(s) {', '.join(unknown)}; valid: {', '.join(fields)}")
        parsed = {}
        for name, value in values.items():
            try:
                parsed[name] = None if value is None else fields[name].metadata["parse"](value)
            except (TypeError, ValueError):
                raise AnomsynthError(f"edit setting {name} cannot be {value!r}") from None
        return cls(**parsed)

    def cli_args(self) -> list[str]:
        """The ``python -m anomsynth edit``/``detect`` options that give this config."""
        args = []
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if value is not None:
                args += [f"--{f.name.replace('_', '-')}", repr(value) if isinstance(value, float) else str(value)]
        return args


@dataclass(frozen=True)
class SamplerConfig:
    """An EditConfig in the sampler's units (lam in [-1, 1] units, see guidance.py); the
    defaults are EditConfig's."""

    guidance: str = EditConfig.guidance
    lam: float = 0.0
    sampler: str = EditConfig.sampler
    steps: int | None = EditConfig.steps  # None: resolve_steps (DDIM 50, DDPM every timestep)
    t_start: int | None = None  # paper units 1..T; None: start from pure noise at T (an edit's default: EditConfig)
    eta: float = EditConfig.eta  # DDIM only
    evaluate_at: str = EditConfig.evaluate_at
    robust_scale: float | None = EditConfig.robust_scale

    @property
    def resolved_steps(self) -> int | None:
        return resolve_steps(self.sampler, self.steps)

    def validate(self, timesteps: int) -> None:
        EditConfig(guidance=self.guidance, sampler=self.sampler, steps=self.steps, eta=self.eta,
                   evaluate_at=self.evaluate_at, robust_scale=self.robust_scale).validate()
        check_t_start(self.t_start, timesteps)
        if not np.isfinite(self.lam) or self.lam < 0:
            raise AnomsynthError(f"guidance strength must be a finite number >= 0, got lam = {self.lam}")
