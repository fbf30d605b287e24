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
from dataclasses import dataclass

from anomsynth import settings
from anomsynth.diffusion.guidance import GUIDANCE_MODES, lam_from_strength
from anomsynth.errors import AnomsynthError
from anomsynth.settings import setting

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
IMAGE_GUIDANCE_MODES = tuple(m for m in GUIDANCE_MODES if m != "ideal")  # ideal needs the analytic model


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
    """DDIM eta against EditConfig's declaration ([0, 1]), or a one-line AnomsynthError."""
    settings.check_value("eta", settings.field_of(EditConfig, "eta").metadata, eta)


def check_samples(samples: int, name: str = "samples") -> None:
    """A number of samples (seeds) against EditConfig's declaration (1..MAX_SAMPLES), or a
    one-line AnomsynthError naming ``name``."""
    settings.check_value(name, settings.field_of(EditConfig, "samples").metadata, samples)


def optional_int(text) -> int | None:
    return None if text is None or str(text).lower() == "none" else int(text)


def optional_float(text) -> float | None:
    return None if text is None or str(text).lower() == "none" else float(text)


@dataclass(frozen=True)
class EditConfig(settings.JsonSettings):
    """Settings of an edit (frozen: derive variants with ``dataclasses.replace``); checked on
    creation against each field's declaration (one-line AnomsynthError naming the field)."""

    guidance: str = setting("reverse", "guidance mode (see guidance.py)", choices=GUIDANCE_MODES)
    strength: float = setting(
        3e3,
        "authors' scale: objective = -strength * mean squared difference in [-1, 1] "
        "(default chosen on validation scenes with t_start 600; the authors' figures: 1e4-3e4 "
        "from pure noise)",
        parse=float, min=0.0, max=MAX_STRENGTH, unit="authors' scale", typical=(1e2, 1e6),
    )
    sampler: str = setting("ddim", "reverse sampler", choices=SAMPLERS)
    steps: int | None = setting(None, "reverse steps; None: 8 for DDIM (with 6 samples: chosen on validation scenes), "
                                      "every timestep for DDPM", parse=int, min=1, typical=(1, 1000))
    t_start: int | None = setting(600, "start from the input noised to this t (1..T); None: from pure noise at T "
                                       "(the paper); default 600, chosen on validation scenes",
                                  parse=int, optional=True, min=1)
    eta: float = setting(0.0, "DDIM eta (0 deterministic, 1 DDPM-like)", parse=float, min=0.0, max=1.0)
    evaluate_at: str = setting("x_t", "where g is evaluated: x_t (any sampler), or the step's mean (the authors; "
                                      "DDPM over every timestep only)", choices=EVALUATION_POINTS)
    seed: int = setting(0, "seed of the first sample; sample k uses seed + k", min=0)
    samples: int = setting(
        DEFAULT_SAMPLES,
        "edits per image (seeds seed .. seed + N - 1, one sampler batch); the anomaly "
        "map is the mean of their maps (default 6 x 8 steps, the denoiser calls of "
        "1 x 50, chosen on validation scenes)",
        min=1, max=MAX_SAMPLES, typical=(1, 32),
    )
    robust_scale: float | None = setting(
        None,
        "None: the paper's squared difference; c > 0 ([-1, 1] units): a robust "
        "(Geman-McClure) similarity that stops pulling pixels differing from the "
        "input by much more than c",
        parse=float, min=0.0, min_open=True, max=10.0, unit="[-1, 1] units",
    )

    _what = "edit setting"

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """Checks that need no model (the sampler checks the rest: t_start <= T, the combination)."""
        settings.settle(self)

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

    def cli_args(self) -> list[str]:
        """The ``python -m anomsynth edit``/``detect`` options that give this config."""
        return settings.command_args(self)


def _as_edit(name: str, default=dataclasses.MISSING) -> dataclasses.Field:
    """A field declared as EditConfig's ``name`` (its default unless ``default`` is given)."""
    f = settings.field_of(EditConfig, name)
    meta = {**f.metadata, "optional": f.metadata["optional"] or default is None}
    return dataclasses.field(default=f.default if default is dataclasses.MISSING else default, metadata=meta)


@dataclass(frozen=True)
class SamplerConfig:
    """An EditConfig in the sampler's units (lam in [-1, 1] units, see guidance.py); the fields and
    their bounds are EditConfig's (checked on creation; t_start against T by :meth:`validate`)."""

    guidance: str = _as_edit("guidance")
    lam: float = setting(0.0, "guidance strength in the sampler's units: strength / values per sample",
                         parse=float, min=settings.field_of(EditConfig, "strength").metadata["min"], cli=None)
    sampler: str = _as_edit("sampler")
    steps: int | None = _as_edit("steps")  # None: resolve_steps (DDIM 50, DDPM every timestep)
    t_start: int | None = _as_edit("t_start", None)  # paper units 1..T; None: from pure noise at T
    eta: float = _as_edit("eta")  # DDIM only
    evaluate_at: str = _as_edit("evaluate_at")
    robust_scale: float | None = _as_edit("robust_scale")

    def __post_init__(self):
        settings.settle(self)

    @property
    def resolved_steps(self) -> int | None:
        return resolve_steps(self.sampler, self.steps)

    def validate(self, timesteps: int) -> None:
        settings.check(self)
        check_t_start(self.t_start, timesteps)
