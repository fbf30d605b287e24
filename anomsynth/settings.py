"""Settings declared once: a config's field carries its help, bounds, choices and option name.

::

    strength: float = setting(3e3, "guidance strength", min=0, max=1e9, unit="authors' scale")

From that one declaration come the config's checks on construction (:func:`check`, one-line
:class:`~anomsynth.errors.AnomsynthError` naming the field and its allowed values), its JSON form
(:func:`to_dict` / :func:`from_dict`), the command line's options (:func:`add_options`,
:func:`option_values`) and the app's controls and their bounds (``anomsynth.ui``).

Metadata keys (all optional): ``help``; ``parse`` (text or JSON value -> value); ``kind`` (the
value's type, int, float, str or bool, from the default or ``parse``: checked on construction, so
``samples=2.5`` or ``strength="3e3"`` is refused, not carried to the sampler); ``format``
(value -> the option's text, e.g. ``(0.5, 1.0)`` -> ``"0.5,1"``); ``choices``; ``min`` / ``max``
(inclusive; ``min_open`` makes the lower one exclusive), checked on every element of a tuple;
``optional`` (None is allowed); ``cli`` (the option's name, ``None``: no option); ``metavar``;
``unit``; ``typical`` ((low, high), the range a slider covers, inside min..max).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import numbers
import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from anomsynth.errors import AnomsynthError

DEFAULT_CLI = "default"  # ``cli`` metadata: the option named after the field (``--t-start`` for t_start)


def setting(default: Any = dataclasses.MISSING, help: str = "", *, parse: Callable | None = None,
            format: Callable | None = None, choices: Iterable | None = None, min: float | None = None,
            max: float | None = None, min_open: bool = False, optional: bool | None = None,
            cli: str | None = DEFAULT_CLI, metavar: str | None = None, unit: str | None = None,
            typical: tuple | None = None, default_factory: Callable | None = None) -> dataclasses.Field:
    """A dataclass field with its declaration in ``metadata`` (see the module docstring)."""
    if optional is None:
        optional = default is None
    if parse is None:
        known = default if default_factory is None else default_factory()
        parse = _parser_for(known)
    metadata = {"help": help, "parse": _or_none(parse) if optional else parse, "kind": _kind_of(parse),
                "format": format,
                "choices": None if choices is None else tuple(choices), "min": min, "max": max,
                "min_open": min_open, "optional": optional, "cli": cli, "metavar": metavar, "unit": unit,
                "typical": typical}
    if default_factory is not None:
        return dataclasses.field(default_factory=default_factory, metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def _kind_of(parse: Callable) -> type | None:
    """The type a field's values have (checked by :func:`check_value`), from its parser."""
    return {int: int, float: float, str: str, parse_bool: bool}.get(parse)


def _parser_for(value) -> Callable:
    if isinstance(value, bool):
        return parse_bool
    if isinstance(value, (int, float, str)):
        return type(value)
    return lambda v: v


def _or_none(parse: Callable) -> Callable:
    def parse_optional(value):
        return None if value is None or (isinstance(value, str) and value.strip().lower() == "none") else parse(value)

    return parse_optional


def parse_bool(value) -> bool:
    if isinstance(value, bool):
        return value
    text = str(value).strip().lower()
    if text in ("1", "true", "yes", "on"):
        return True
    if text in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"not a yes/no value: {value!r}")


def parse_list(item: Callable = str) -> Callable:
    """A parser of several values: ``"a,b"`` (commas) or a JSON list -> a tuple of ``item``."""

    def parse(value) -> tuple:
        parts = value.split(",") if isinstance(value, str) else list(value)
        return tuple(item(p.strip() if isinstance(p, str) else p) for p in parts if not (isinstance(p, str)
                                                                                       and not p.strip()))

    return parse


def format_list(values) -> str:
    """``(0.5, 1.0, 2.0)`` -> ``"0.5,1,2"`` (the option's text of a tuple)."""
    return ",".join(f"{v:g}" if isinstance(v, float) else str(v) for v in values)


def declared(cls) -> list[dataclasses.Field]:
    """The fields of a config class that carry a declaration."""
    return [f for f in dataclasses.fields(cls) if "help" in f.metadata]


def field_of(cls, name: str) -> dataclasses.Field:
    for f in dataclasses.fields(cls):
        if f.name == name:
            return f
    raise KeyError(name)


def default_of(f: dataclasses.Field):
    return f.default_factory() if f.default is dataclasses.MISSING else f.default


def interval(meta: dict) -> str:
    """The allowed range of a declaration in words: ``in [0, 1e+09]``, ``in (0, 10]``, ``at least 1``."""
    low, high = meta.get("min"), meta.get("max")
    if low is not None and high is not None:
        return f"in {'(' if meta.get('min_open') else '['}{low:g}, {high:g}]"
    if low is not None:
        return f"{'above' if meta.get('min_open') else 'at least'} {low:g}"
    return f"at most {high:g}"


def check_value(name: str, meta: dict, value) -> None:
    """One field's value against its declaration, or a one-line AnomsynthError naming the field
    and what it allows."""
    if value is None:
        if meta.get("optional"):
            return
        raise AnomsynthError(f"{name} must be given (it cannot be None)")
    kind = meta.get("kind")
    if kind is not None and not _is_kind(value, kind):
        wanted = {int: "a whole number", float: "a number", str: "a text", bool: "true or false"}[kind]
        raise AnomsynthError(f"{name} must be {wanted}, got {value!r}")
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise AnomsynthError(f"unknown {name} {value!r}; choose one of {', '.join(map(str, choices))}")
    low, high = meta.get("min"), meta.get("max")
    if low is None and high is None:
        return
    several = isinstance(value, (tuple, list))
    allowed = ("numbers each " if several else "") + interval(meta) + (" (or None)" if meta.get("optional") else "")
    if several and not value:
        raise AnomsynthError(f"{name} must be one or more numbers, each {interval(meta)}")
    for v in value if several else (value,):
        try:
            number = float(v)
        except (TypeError, ValueError):
            raise AnomsynthError(f"{name} must be {allowed}, got {value!r}") from None
        if not math.isfinite(number):
            raise AnomsynthError(f"{name} must be a finite number {interval(meta)}, got {value!r}")
        if (low is not None and (number <= low if meta.get("min_open") else number < low)) or (
                high is not None and number > high):
            raise AnomsynthError(f"{name} must be {allowed}, got {value!r}")


def _is_kind(value, kind: type) -> bool:
    if kind is bool:
        return isinstance(value, bool)
    if kind is int:
        return isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if kind is float:
        return isinstance(value, numbers.Real) and not isinstance(value, bool)
    return isinstance(value, kind)


def check(config) -> None:
    """Every declared field of ``config`` against its declaration (run by the configs on creation)."""
    for f in declared(type(config)):
        check_value(f.name, f.metadata, getattr(config, f.name))


def settle(config) -> None:
    """Run on creation: file paths (``os.PathLike``) given for text fields become ``str`` (so the
    config saves as JSON), then :func:`check`."""
    for f in declared(type(config)):
        value = getattr(config, f.name)
        if f.metadata.get("kind") is str and isinstance(value, os.PathLike):
            object.__setattr__(config, f.name, os.fspath(value))  # frozen configs too
    check(config)


# --- JSON ---------------------------------------------------------------------------------------


def to_dict(config) -> dict:
    """JSON values of the fields: nested configs as dicts, tuples as lists (what reading the
    JSON back gives; :func:`from_dict` turns them into the fields' types again)."""
    return _json_value(dataclasses.asdict(config))


def _json_value(value):
    if isinstance(value, dict):
        return {k: _json_value(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_value(v) for v in value]
    return value


def from_dict(cls, values: dict, what: str = "setting"):
    """Inverse of :func:`to_dict`: ``cls(**values)`` with each value parsed as its field declares
    (strings as the command line gives them, lists for tuples, dicts for nested configs); unknown
    names are refused in one line."""
    if not isinstance(values, dict):
        raise AnomsynthError(f"{cls.__name__} needs a JSON object of settings, got {type(values).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(fields))
    if unknown:
        raise AnomsynthError(f"unknown {what}(s) {', '.join(unknown)}; valid: {', '.join(fields)}")
    parsed = {}
    for name, value in values.items():
        f = fields[name]
        nested = default_of(f) if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING \
            else None
        try:
            if dataclasses.is_dataclass(nested) and isinstance(value, dict):
                parsed[name] = from_dict(type(nested), value, what)
            elif "parse" in f.metadata:
                parsed[name] = f.metadata["parse"](value)
            else:
                parsed[name] = value
        except (TypeError, ValueError):
            raise AnomsynthError(f"{what} {name} cannot be {value!r}") from None
    return cls(**parsed)


def read_json(source: str | Path) -> Any:
    """A JSON document from a file path or from JSON text; a one-line error otherwise."""
    text = str(source)
    if not text.lstrip().startswith(("{", "[")):
        try:
            text = Path(source).read_text()
        except OSError as error:
            raise AnomsynthError(f"cannot read settings file {source} ({error.strerror})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as error:
        raise AnomsynthError(f"settings are not valid JSON ({error.msg} at line {error.lineno})") from None


def dumps(values: dict) -> str:
    return json.dumps(values, indent=2) + "\n"


class JsonSettings:
    """Saving and reading a config as JSON (mixed into the configs): ``to_dict`` / ``from_dict``,
    ``to_json`` / ``from_json`` (text or a file), ``save(path)``; ``from_dict(c.to_dict()) == c``.
    ``_what`` names the settings in messages (``unknown edit setting(s) ...``)."""

    _what = "setting"

    def to_dict(self) -> dict:
        """JSON-able field values (nested configs as dicts)."""
        return to_dict(self)

    @classmethod
    def from_dict(cls, values: dict):
        """Inverse of :meth:`to_dict`; values may be strings (parsed as the command line parses them)."""
        return from_dict(cls, values, cls._what)

    def to_json(self) -> str:
        return dumps(self.to_dict())

    @classmethod
    def from_json(cls, source: str | Path):
        """From :meth:`to_json`'s text or a file holding it."""
        return cls.from_dict(read_json(source))

    def save(self, path: str | Path) -> Path:
        """Write :meth:`to_json` to ``path``; returns it."""
        path = Path(path)
        try:
            path.write_text(self.to_json())
        except OSError as error:
            raise AnomsynthError(f"cannot write settings file {path} ({error.strerror})") from None
        return path


# --- command line -------------------------------------------------------------------------------


def option_name(f: dataclasses.Field) -> str | None:
    """The option of a field (``--t-start``), or None for a field with no option."""
    cli = f.metadata.get("cli", DEFAULT_CLI)
    if cli is None:
        return None
    return f"--{f.name.replace('_', '-')}" if cli == DEFAULT_CLI else cli


class OptionType:
    """An option's ``type``: the field's parser and its bounds (so a bad value is refused by the
    parser, naming the option and the range)."""

    def __init__(self, name: str, meta: dict):
        self.name, self.meta = name, meta
        self.min, self.max = meta.get("min"), meta.get("max")
        self.__name__ = name

    def __call__(self, text):
        try:
            value = self.meta["parse"](text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"cannot read {text!r}") from None
        except AnomsynthError as error:
            raise argparse.ArgumentTypeError(str(error)) from None
        try:
            check_value(self.name, {**self.meta, "choices": None}, value)
        except AnomsynthError as error:
            raise argparse.ArgumentTypeError(str(error)) from None
        return value


def add_options(group, cls, names: Iterable[str] | None = None, choices: dict | None = None,
                action: type[argparse.Action] | None = None, nested: bool = True) -> list[str]:
    """One option per declared field of ``cls`` (or those in ``names``), its default, help,
    choices and bounds from the field; ``choices`` narrows them per field; fields of a nested
    config without an option of its own (e.g. ``sam_settings``) that declare one are added too.
    Returns the dest names."""
    dests = []
    for f in dataclasses.fields(cls):
        if names is not None and f.name not in names:
            continue
        default = default_of(f) if (f.default is not dataclasses.MISSING
                                    or f.default_factory is not dataclasses.MISSING) else None
        if nested and dataclasses.is_dataclass(default) and option_name(f) is None:
            for inner in declared(type(default)):
                if option_name(inner) is not None:
                    dests.append(_add_option(group, inner, getattr(default, inner.name), None, action))
            continue
        if "help" not in f.metadata or option_name(f) is None:
            continue
        dests.append(_add_option(group, f, default, (choices or {}).get(f.name), action))
    return dests


def _add_option(group, f: dataclasses.Field, default, narrowed, action) -> str:
    meta = f.metadata
    shown = meta["format"](default) if meta.get("format") and default is not None else default
    kwargs = dict(type=OptionType(f.name, meta), default=shown, help=option_help(meta))
    if narrowed is not None or meta.get("choices") is not None:
        kwargs["choices"] = tuple(narrowed if narrowed is not None else meta["choices"])
    if meta.get("metavar"):
        kwargs["metavar"] = meta["metavar"]
    if action is not None:
        kwargs["action"] = action
    group.add_argument(option_name(f), **kwargs)
    return dest_of(f)


def option_help(meta: dict) -> str:
    """A field's help with its allowed range and unit: ``eta ... (in [0, 1])``."""
    extra = []
    if meta.get("min") is not None or meta.get("max") is not None:
        extra.append(interval(meta))
    if meta.get("unit"):
        extra.append(meta["unit"])
    return meta["help"] + (f" ({'; '.join(extra)})" if extra else "")


def command_args(config, names: Iterable[str] | None = None) -> list[str]:
    """The options that give ``config``'s values (fields with an option, None values left out),
    as :func:`add_options` reads them: ``["--strength", "3000.0", ...]``."""
    args = []
    for f in declared(type(config)):
        value = getattr(config, f.name)
        if (names is not None and f.name not in names) or option_name(f) is None:
            continue
        if value is None:  # "none" where the option's default is not None (t_start: from pure noise)
            if default_of(f) is not None:
                args += [option_name(f), "none"]
            continue
        text = f.metadata["format"](value) if f.metadata.get("format") else (
            repr(value) if isinstance(value, float) else str(value))
        args += [option_name(f), text]
    return args


def dest_of(f: dataclasses.Field) -> str:
    """The attribute of the parsed arguments that holds a field's option (``--ddpm-dim``: ddpm_dim)."""
    return option_name(f).lstrip("-").replace("-", "_")


def option_values(cls, args: argparse.Namespace, names: Iterable[str] | None = None) -> dict:
    """The field values of ``cls`` parsed by :func:`add_options` (nested configs rebuilt from
    their options, the rest of them at their defaults)."""
    values = {}
    for f in dataclasses.fields(cls):
        if names is not None and f.name not in names:
            continue
        default = default_of(f) if (f.default is not dataclasses.MISSING
                                    or f.default_factory is not dataclasses.MISSING) else None
        if dataclasses.is_dataclass(default) and option_name(f) is None:
            inner = {g.name: getattr(args, dest_of(g)) for g in declared(type(default))
                     if option_name(g) is not None and hasattr(args, dest_of(g))}
            values[f.name] = dataclasses.replace(default, **inner)
        elif "help" in f.metadata and option_name(f) is not None and hasattr(args, dest_of(f)):
            value = getattr(args, dest_of(f))
            values[f.name] = f.metadata["parse"](value) if isinstance(value, str) else value
    return values
