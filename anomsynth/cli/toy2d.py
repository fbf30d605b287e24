"""``python -m anomsynth toy2d``: every guidance mode on a 2-D Gaussian mixture vs. the exact target.

The mixture is JSON, ``[{"weight": w, "mean": [m1, m2], "cov": [[a, b], [b, c]]}, ...]`` (or
``@file.json``, or a preset's name). The JSON written holds the settings, the exact guided
target (``target.components``: weight, mean, cov of each; its mean and cov) and per mode the
samples' ``mean``, ``cov``, ``component_mass``, ``outside_target`` (the share outside every
target component's 99.9 % ellipse) and ``distance`` (sliced W1 to the target), each with a 95 %
half-width (``*_ci95``), or ``diverged`` with the step.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from anomsynth.cli.common import add_settings_args, settings_from_args
from anomsynth.cli.toy import float_list
from anomsynth.diffusion.toy2d import (
    DEFAULT_PRESET,
    MODES,
    PRESETS,
    Toy2DExperiment,
    report,
    run_toy2d,
    write_recording,
)
from anomsynth.errors import AnomsynthError

SETTINGS = ("sampler", "steps", "eta", "evaluate_at", "seed")


def mode_list(text: str) -> tuple[str, ...]:
    return tuple(m.strip() for m in str(text).split(",") if m.strip())


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("toy2d", help="every guidance mode on a 2-D Gaussian mixture (no weights needed)",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--mixture", default=DEFAULT_PRESET,
                        help=f"the prior: JSON, @file.json or a preset ({'; '.join(PRESETS)}) "
                             f"(default: {DEFAULT_PRESET!r})")
    parser.add_argument("--input", type=float_list, default=None,
                        help="y1,y2, the input to stay close to (default: the preset's, else 0,0)")
    parser.add_argument("--lam", type=float, default=None,
                        help="lambda of r = exp(-lam ||x0 - y||^2) (default: the preset's, else 2)")
    parser.add_argument("--modes", type=mode_list, default=MODES, help=f"comma-separated (default: {','.join(MODES)})")
    parser.add_argument("--samples", type=int, default=1000, help="samples per mode (default 1000)")
    parser.add_argument("--timesteps", type=int, default=1000, help="T of the linear schedule (default 1000)")
    parser.add_argument("-o", "--output", type=Path, default=None, help="write the JSON here (default: print it)")
    parser.add_argument("--rerun", type=Path, default=None, help="write a Rerun recording (.rrd) of the paths")
    parser.add_argument("--paths", type=int, default=200, help="samples per mode recorded with --rerun (default 200)")
    add_settings_args(parser, "sampling (as for edit)", SETTINGS)
    parser.set_defaults(func=run)


def read_mixture(text: str) -> tuple[list, list | None, float | None]:
    """(components, the preset's y or None, the preset's lam or None) from --mixture."""
    if text in PRESETS:
        components, y, lam, _ = PRESETS[text]
        return components, y, lam
    if text.startswith("@"):
        path = Path(text[1:])
        if not path.is_file():
            raise AnomsynthError(f"no mixture file {path.name}")
        text = path.read_text()
    try:
        components = json.loads(text)
    except json.JSONDecodeError as error:
        raise AnomsynthError(f"--mixture is neither a preset nor valid JSON ({error})") from None
    return components, None, None


def run(args: argparse.Namespace) -> int:
    components, preset_y, preset_lam = read_mixture(args.mixture)
    y = args.input if args.input is not None else (preset_y or [0.0, 0.0])
    lam = args.lam if args.lam is not None else (preset_lam if preset_lam is not None else 2.0)
    if args.rerun is not None and args.paths < 1:
        raise AnomsynthError("--paths must be at least 1 to record")
    experiment = Toy2DExperiment(components, list(y), float(lam), args.modes, args.samples,
                                 timesteps=args.timesteps, paths=args.paths if args.rerun else 0,
                                 **settings_from_args(args, SETTINGS))
    result = run_toy2d(experiment)
    if args.rerun is not None:
        write_recording(result, args.rerun)
    text = json.dumps(report(result), indent=1)
    if args.output is None:
        print(text)
    else:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(text + "\n")
    return 0
