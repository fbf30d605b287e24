"""``python -m anomsynth compare INPUT -o OUTDIR --guidance reverse,forward,mismatched``: the same
image edited with several guidance modes in lockstep (the same seed: the same initial noise and
the same per-step noise), each edit analysed the same way.

Writes ``OUTDIR/<mode>/edited.png`` and ``anomaly.npy``, ``compare.png`` (every mode's edit and
map, the maps on one shared colour scale), ``divergence.json`` and ``divergence.png`` (per step,
the RMS distance between every pair of modes' x_t and mu0(x_t)), ``compare.json``. With
``--rerun F.rrd``: one recording, one ``step`` timeline, one entity subtree per mode.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict

import numpy as np

from anomsynth.analysis.score import rgb_difference
from anomsynth.cli.common import add_analysis_args, add_edit_args, add_model_args, detector_from_args, output_folder
from anomsynth.cli.detect import add_max_side_arg, load_input
from anomsynth.imageio import save_image

DEFAULT_MODES = "reverse,forward,mismatched"


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("compare", help="guidance modes side by side, in lockstep", description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter, conflict_handler="resolve")
    parser.add_argument("input", metavar="INPUT")
    parser.add_argument("-o", "--out", required=True, help="output folder")
    parser.add_argument("--rerun", default=None, metavar="FILE.rrd", help="record every mode's steps to one Rerun file")
    add_max_side_arg(parser)
    add_model_args(parser)
    add_edit_args(parser)
    parser.add_argument(
        "--guidance",
        default=DEFAULT_MODES,
        help=f"comma-separated modes: reverse, reverse-approx, forward, mismatched, none (default {DEFAULT_MODES})",
    )
    add_analysis_args(parser)
    parser.set_defaults(func=run, embedding="none")  # the instruments draw no t-SNE


def run(args: argparse.Namespace) -> int:
    from anomsynth.explore.compare import compare_modes, mode_label, parse_modes
    from anomsynth.explore.figures import compare_figure, divergence_figure

    modes = parse_modes(args.guidance)
    image = load_input(args)
    detector = detector_from_args(args, guidance=modes[0])
    recorder = None
    if args.rerun:
        from anomsynth.recording import StepRecorder

        recorder = StepRecorder(args.rerun, application="anomsynth-compare", prefixes=modes)
    started = time.perf_counter()
    callback = (lambda mode, record: recorder.log_step(record, mode)) if recorder is not None else None
    result = compare_modes(detector, image, modes, seed=args.seed, callback=callback)
    elapsed = time.perf_counter() - started
    out = output_folder(args.out)
    for mode, run_ in result.runs.items():
        save_image(run_.edited, out / mode / "edited.png")
        np.save(out / mode / "anomaly.npy", run_.anomaly)
        if recorder is not None:
            recorder.log_images(inputs=image[None], edited=run_.edited[None], prefix=mode)
            rgbdiff = rgb_difference(image[None], run_.edited[None])[0].numpy()
            recorder.log_maps(
                anomaly=run_.anomaly, rgbdiff=rgbdiff, segments=result.segment_ids, image=image, prefix=mode
            )
    if recorder is not None:
        recorder.close()
    divergence = result.divergence()
    (out / "divergence.json").write_text(json.dumps({
        "distance": "per step, RMS over all values ([-1, 1] model range) of the difference between two modes",
        **divergence}, indent=1) + "\n")
    compare_figure(result, out / "compare.png")
    divergence_figure(divergence, out / "divergence.png")
    (out / "compare.json").write_text(
        json.dumps(
            {
                "input": str(args.input),
                "model": str(args.model),
                "modes": modes,
                "labels": {m: mode_label(m, detector.config.edit.strength) for m in modes},  # none: no strength
                "seed": result.seed,
                "edit": asdict(detector.config.edit),
                "mean_anomaly": {m: float(r.anomaly.mean()) for m, r in result.runs.items()},
                "timings": result.timings,
                "seconds": elapsed,
            },
            indent=2,
            default=str,
        )
        + "\n"
    )
    labels = ", ".join(mode_label(m, detector.config.edit.strength) for m in result.runs)
    print(f"{len(result.runs)} modes compared in {elapsed:.1f} s ({labels}) -> {out}")
    return 0
