"""Method names to :class:`~anomsynth.eval.methods.Method` objects: ``ours[features=rgb,segments=none]``
parsed into overrides (the syntax is described in :mod:`anomsynth.eval.methods`), the instrument rows
``--samples`` / ``--anytime`` add, and the stable hash of a config that keys the cache."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re

from anomsynth.analysis.analyzer_config import AnalyzerConfig
from anomsynth.diffusion.edit_config import MAX_SAMPLES, EditConfig
from anomsynth.errors import AnomsynthError
from anomsynth.eval.methods import (
    ANALYSIS_KEYS,
    BASELINE_KEYS,
    BUILTIN,
    DEFAULT_METHODS,
    EDIT_KEYS,
    INSTRUMENT_KEYS,
    Method,
)


def split_names(text: str) -> list[str]:
    """Split ``"a,b[x=1,y=2],c"`` at commas outside brackets."""
    names, depth, current = [], 0, ""
    for ch in text:
        depth += ch == "["
        depth -= ch == "]"
        if ch == "," and depth == 0:
            names.append(current.strip())
            current = ""
        else:
            current += ch
    if depth != 0:
        raise AnomsynthError(f"unbalanced brackets in methods {text!r}")
    names.append(current.strip())
    return [n for n in names if n]


def _parse_value(key: str, text: str, target):
    kind = None
    for f in dataclasses.fields(target) if target else ():
        if f.name == key:
            kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
    if text.lower() == "none" and (kind is None or "None" in kind):
        return None
    if kind and kind.startswith("tuple["):  # several values joined by "+" (commas separate overrides)
        parts = [p.strip() for p in text.split("+") if p.strip()]
        if kind.startswith("tuple[float"):
            try:
                return tuple(float(p) for p in parts)
            except ValueError:
                raise AnomsynthError(f"{key} takes numbers joined by '+', got {text!r}") from None
        return tuple(parts)
    for caster in ((int,) if kind and kind.startswith("int") else ()) + (
        (float,) if kind and ("float" in kind or "int" in kind) else ()
    ):
        try:
            return caster(text)
        except ValueError:
            pass
    if kind is None:  # estimator parameter: number if it looks like one
        for caster in (int, float):
            try:
                return caster(text)
            except ValueError:
                pass
    return text


def resolve(name: str) -> Method:
    """``"ours"`` or ``"ours[features=rgb,segments=none]"`` -> :class:`Method`."""
    match = re.fullmatch(r"\s*([A-Za-z0-9_-]+)\s*(?:\[(.*)\])?\s*", name)
    if not match:
        raise AnomsynthError(f"cannot read method {name!r}; write NAME or NAME[key=value,...]")
    base_name, overrides = match.group(1), match.group(2)
    if base_name not in BUILTIN:
        raise AnomsynthError(f"unknown method {base_name!r}; choose one of {', '.join(BUILTIN)}")
    base = BUILTIN[base_name]
    if not overrides:
        return base
    edit, analysis, options = dict(base.edit), dict(base.analysis), dict(base.baseline_options)
    instruments = {"anytime": base.anytime}
    pairs = {}
    for part in split_names(overrides):
        if "=" not in part:
            raise AnomsynthError(f"method override {part!r} in {name!r} is not key=value")
        key, value = (s.strip() for s in part.split("=", 1))
        key = key.replace("-", "_")
        if base.is_oracle and (key in EDIT_KEYS or key in INSTRUMENT_KEYS or key == "samples"):
            raise AnomsynthError(f"{base_name!r} makes no edit (its edit is the clean twin): {key!r} does not apply")
        if key in INSTRUMENT_KEYS and not base.is_baseline:
            instruments[key] = _parse_instrument(key, value, name)
        elif key == "samples" and not base.is_baseline:
            edit[key] = _parse_samples(value, name)
        elif base.is_baseline:
            options[key] = _parse_value(key, value, AnalyzerConfig if key in BASELINE_KEYS else None)
        elif key in EDIT_KEYS:
            edit[key] = _parse_value(key, value, EditConfig)
        elif key in ANALYSIS_KEYS:
            analysis[key] = _parse_value(key, value, AnalyzerConfig)
        else:
            raise AnomsynthError(
                f"unknown setting {key!r} for method {base_name!r}; use an EditConfig or AnalyzerConfig field"
            )
        pairs[key] = value
    canonical = f"{base_name}[{','.join(f'{k}={v}' for k, v in sorted(pairs.items()))}]"
    label = f"{base.label} [{', '.join(f'{k}={v}' for k, v in sorted(pairs.items()))}]"
    return Method(canonical, label, base.group, base.paper_row, edit=edit, analysis=analysis,
                  baseline=base.baseline, baseline_options=options, edit_source=base.edit_source, **instruments)


def _parse_samples(value: str, name: str) -> int:
    """``samples=N`` -> N in 1..MAX_SAMPLES."""
    try:
        n = int(value)
    except ValueError:
        n = 0
    if not 1 <= n <= MAX_SAMPLES:
        raise AnomsynthError(f"samples={value!r} in method {name!r}: write a whole number from 1 to {MAX_SAMPLES}")
    return n


def _parse_instrument(key: str, value: str, name: str):
    """``anytime=k/K`` -> (k, K) with 1 <= k <= K."""
    try:
        k, total = (int(v) for v in value.split("/"))
        if 1 <= k <= total:
            return (k, total)
    except ValueError:
        pass
    raise AnomsynthError(f"{key}={value!r} in method {name!r}: write k/K with 1 <= k <= K")


def with_instruments(methods: list[Method], samples: int = 0, anytime: int = 0, target: str = "ours") -> list[Method]:
    """``methods`` plus ``target[samples=N]`` (``eval --samples N``, N >= 1; 0: none) and
    ``target[anytime=k/K]`` for k = 1..K-1 (``eval --anytime K``; k = K is ``target`` itself)."""
    if not 0 <= samples <= MAX_SAMPLES or anytime < 0:
        raise AnomsynthError(f"--samples must be in 0..{MAX_SAMPLES} and --anytime >= 0, got {samples} and {anytime}")
    extra = ([f"{target}[samples={samples}]"] if samples else []) + \
        [f"{target}[anytime={k}/{anytime}]" for k in range(1, anytime)]
    if extra and target not in {m.name for m in methods}:
        methods = methods + [resolve(target)]
    names = {m.name for m in methods}
    return methods + [m for m in map(resolve, extra) if m.name not in names]


def resolve_all(text: str | list[str] | None) -> list[Method]:
    names = list(DEFAULT_METHODS) if not text else (split_names(text) if isinstance(text, str) else list(text))
    methods = [resolve(n) for n in names]
    seen = set()
    unique = [m for m in methods if not (m.name in seen or seen.add(m.name))]
    return unique


def config_key(config) -> str:
    """A short stable hash of a dataclass config (what an edit / analysis depends on)."""
    data = dataclasses.asdict(config)
    return hashlib.sha1(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()[:12]


__all__ = ["resolve", "resolve_all", "split_names", "config_key", "with_instruments"]
