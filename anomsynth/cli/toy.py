"""``python -m anomsynth toy``: guided sampling of the analytic Gaussian model vs. the exact target."""

from __future__ import annotations

import argparse
import json

from anomsynth.cli.common import add_settings_args, settings_from_args
from anomsynth.diffusion.toy import SHARED_SETTINGS, ToyExperiment, run_toy
from anomsynth.errors import AnomsynthError


def float_list(text: str) -> list[float]:
    try:
        return [float(v) for v in str(text).split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or comma-separated numbers, got {text!r}") from None


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("toy", help="the analytic Gaussian example (no weights needed)",
                                   description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--prior-mean", type=float_list, default=[0.5], help="m, or m1,m2,... per dimension")
    parser.add_argument("--prior-std", type=float_list, default=[0.3])
    parser.add_argument("--input", type=float_list, default=[-0.5], help="y, the input to stay close to")
    parser.add_argument("--lam", type=float, default=2.0, help="lambda of r_sim = exp(-lam ||x - y||^2)")
    parser.add_argument("--samples", type=int, default=4000)
    parser.add_argument("--timesteps", type=int, default=1000)
    parser.add_argument("--json", action="store_true", help="print JSON only")
    add_settings_args(parser, "sampling (as for edit)", SHARED_SETTINGS)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.lam < 0:
        raise AnomsynthError("--lam must be >= 0")
    report = run_toy(ToyExperiment(
        prior_mean=args.prior_mean, prior_std=args.prior_std, input=args.input, lam=args.lam,
        samples=args.samples, timesteps=args.timesteps, **settings_from_args(args, SHARED_SETTINGS),
    ))
    if args.json:
        print(json.dumps(report))
        return 0
    for key, value in report.items():
        print(f"{key:>24}: {value}")
    return 0
