"""``python -m anomsynth COMMAND ...``: one module per command in this package.

Each command module defines ``add_parser(subparsers)`` (which registers its arguments and sets
``func``) and a ``run(args) -> int``. Errors a user can fix (AnomsynthError) print as one line
``error: ...`` with exit code 2; nothing else is caught.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from anomsynth.errors import AnomsynthError

COMMANDS = (
    "edit",
    "inpaint",
    "toy",
    "toy2d",
    "world",
    "novel",
    "train",
    "analyze",
    "detect",
    "compare",
    "sweep",
    "calibrate",
    "eval",
    "prepare",
    "weights",
    "domain",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m anomsynth", description=__doc__.splitlines()[0])
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"anomsynth.cli.{name}")
        except ModuleNotFoundError as error:
            if error.name == f"anomsynth.cli.{name}":
                continue  # command not built (yet)
            raise
        module.add_parser(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except AnomsynthError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
