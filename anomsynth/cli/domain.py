"""``python -m anomsynth domain FILE...``: is each image a scene of the model's world?

The domain check alone (:mod:`anomsynth.domain`), without editing anything: one line per file
(``in`` or ``OUT``, the score against the threshold, the share of the image's patches the model
denoises unlike the world's), or with ``--json`` a list of objects with ``path``, ``in_domain``,
``score``, ``threshold``, ``unlike``, ``gray``, ``features_logit``, ``net_logit``, ``detail_logit``,
``model`` and ``message``. A file that cannot be read gets a one-line error (on stderr; in the JSON
an object with ``path`` and ``error``) and the others go on; the exit code is 0 once every
readable file has its verdict.
"""

from __future__ import annotations

import argparse
import json
import sys

from anomsynth.cli.common import resolve_device
from anomsynth.domain import GUIDE, check_domain, load_domain_calibration, model_directory
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import load_image


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("domain", help="is each image a scene of the model's world? (no edit)",
                                   description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+", metavar="FILE", help="images (PNG, JPEG, ...)")
    parser.add_argument("--json", action="store_true", help="print a JSON list instead of one line per file")
    parser.add_argument("--model", default="default",
                        help="a model with a domain.json beside it (default: the built-in model, which has one)")
    parser.add_argument("--device", default="auto", help="auto: the first CUDA GPU when there is one, else the CPU")
    parser.set_defaults(func=run)


def verdicts(files, denoiser, calibration):
    """One dict per file: the report's fields and ``path``, or ``path`` and ``error``."""
    for path in files:
        try:
            report = check_domain(load_image(path), denoiser, calibration)
        except AnomsynthError as error:
            yield {"path": str(path), "error": str(error)}
            continue
        yield {"path": str(path), **report.to_dict()}


def line(verdict: dict) -> str:
    """``in   0.84 <= 2.10             scene.png``; ``OUT  9.31 >  2.10  91 % unlike  photo.jpg``."""
    relation = "<=" if verdict["in_domain"] else "> "
    unlike = f"{100 * verdict['unlike']:.0f} % unlike" if not verdict["in_domain"] else ""
    return (f"{'in ' if verdict['in_domain'] else 'OUT'}  {verdict['score']:8.3f} {relation} {verdict['threshold']:.3f}"
            f"  {unlike:<12} {verdict['path']}")


def run(args: argparse.Namespace) -> int:
    from anomsynth.diffusion.loaders import load_model

    calibration = load_domain_calibration(model_directory(args.model))
    if calibration is None:
        raise AnomsynthError(f"the model {args.model!r} has no domain calibration (domain.json beside it); "
                             f"the built-in model has one ({GUIDE})")
    denoiser = load_model(args.model, resolve_device(args.device))
    if not calibration.applies_to(denoiser):
        raise AnomsynthError(f"the domain calibration beside {args.model!r} is for {calibration.image_size}, "
                             f"the model is {denoiser.image_size}")
    results = []
    for verdict in verdicts(args.files, denoiser, calibration):
        results.append(verdict)
        if "error" in verdict:
            print(f"error: {verdict['error']}", file=sys.stderr)
        elif not args.json:
            print(line(verdict), flush=True)
    if args.json:
        print(json.dumps(results, indent=1))
    elif any(not v.get("in_domain", True) for v in results):
        print(f"OUT: not a scene of the {calibration.model} model's world, so its anomaly map would mean nothing "
              f"({GUIDE})")
    return 0
