"""``python -m anomsynth detect INPUT -o OUTDIR``: edit + analyze in one call (the whole method).

Defaults: the built-in model, reverse timestep matching from t = 600, 6 samples of 8 DDIM steps,
CIELAB + texture + RGB difference, each calibrated against the content null and fused, bilateral
upsampling, superpixel segments at four scales; nothing is downloaded. Writes ``edited.png`` (sample 0)
and the analysis outputs.

``--samples N`` (default 6): N seeds (seed .. seed+N-1) in one batch; ``anomaly.npy`` is the mean
of the N maps; with N > 1 also ``uncertainty.npy`` their per-pixel standard deviation,
``samples/`` every edit and map and ``samples.png`` the panel. ``--anytime K``: also the map after
K evenly spaced numbers of steps (``anytime/step_NNN.npy``, NNN = steps done; the last is the
final map) and ``anytime.png``.

``mask.png``: the pixels scoring above a threshold (white), by default the score above which 1 %
of the ID calibration images' pixels lie (the calibration's operating point, ``calibrate``);
``--fpr 0.05`` another such rate, ``--threshold X`` a score of your own. The threshold, its
false-positive rate on the ID calibration images and the fraction flagged go to ``detect.json``.
``--max-side N`` downscales a larger input first, as the app does (its ``command.txt`` says 512).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
from PIL import Image

from anomsynth.analysis.operating_point import (
    DEFAULT_FPR,
    OperatingPoint,
    format_fpr,
    measured_edit,
    settings_differ,
    size_differs,
)
from anomsynth.cli.analyze import write_outputs
from anomsynth.cli.common import (
    add_analysis_args,
    add_edit_args,
    add_model_args,
    detector_from_args,
    output_folder,
    step_observer,
)
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import limit_side, load_image, save_image


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("detect", help="edit and analyze: input image -> anomaly map",
                                   description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("input", metavar="INPUT")
    parser.add_argument("-o", "--out", required=True, help="output folder")
    parser.add_argument("--rerun", default=None, metavar="FILE.rrd", help="record every reverse step to a Rerun file")
    parser.add_argument(
        "--anytime",
        type=int,
        default=0,
        metavar="K",
        help="also write the map after K evenly spaced step counts (anytime/step_NNN.npy, strip figure)",
    )
    parser.add_argument("--anytime-exact", action="store_true",
                        help="score the intermediate anytime maps exactly like the final one (slower)")
    add_max_side_arg(parser)
    mask = parser.add_mutually_exclusive_group()
    mask.add_argument("--fpr", type=float, default=None, metavar="RATE",
                      help=f"mask.png flags the pixels above the score that this fraction of the ID calibration "
                           f"pixels exceed (default {DEFAULT_FPR:g}, where the calibration has an operating point)")
    mask.add_argument("--threshold", type=float, default=None, metavar="X",
                      help="mask.png flags the pixels scoring above X instead")
    add_model_args(parser)
    add_edit_args(parser)
    add_analysis_args(parser)
    parser.set_defaults(func=run)


def add_max_side_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--max-side", type=int, default=None, metavar="N",
                        help="downscale an input whose longer side exceeds N pixels (the app: 512)")


def load_input(args: argparse.Namespace):
    """The input file as ``(3, H, W)`` in [0, 1], downscaled to ``--max-side`` as the app's uploads are."""
    if args.max_side is not None and args.max_side < 1:
        raise AnomsynthError(f"--max-side must be at least 1, got {args.max_side}")
    return limit_side(load_image(args.input), args.max_side)


def mask_threshold(args: argparse.Namespace, point: OperatingPoint | None) -> tuple[float | None, float | None, str]:
    """``(threshold, its ID false-positive rate, how it was chosen)`` for ``mask.png``; None
    where nothing asks for a mask and the calibration has no operating point."""
    if args.threshold is not None:
        return args.threshold, None if point is None else point.fpr_at(args.threshold), "--threshold"
    if args.fpr is not None and not 0.0 < args.fpr < 1.0:
        raise AnomsynthError(f"--fpr is a fraction between 0 and 1 (0.01 = 1 %), got {args.fpr:g}")
    if point is None:
        if args.fpr is not None:
            raise AnomsynthError("--fpr needs a calibration with an operating point (python -m anomsynth calibrate "
                                 "... writes one); give --threshold X instead")
        return None, None, "none"
    fpr = DEFAULT_FPR if args.fpr is None else args.fpr
    return point.threshold_at(fpr), fpr, f"ID pixel FPR {fpr:g}"


def no_point_reason(detector) -> str:
    """Why a detector has no operating point, in words."""
    analysis = detector.analysis_config()
    if analysis.features != "fused":
        return f"operating points are measured for the fused analysis, not --features {analysis.features}"
    if analysis.calibration is None:
        return "the model has no calibration (python -m anomsynth calibrate writes one, with its operating point)"
    return ("the calibration has no operating point (python -m anomsynth calibrate ... --operating-point-only "
            "adds one)")


def run(args: argparse.Namespace) -> int:
    if args.anytime < 0:
        raise AnomsynthError(f"--anytime must be at least 1, got {args.anytime}")
    image = load_input(args)
    detector = detector_from_args(args)
    config = detector.config
    threshold, id_fpr, chosen = mask_threshold(args, detector.operating_point)  # errors before the edit
    point = detector.operating_point
    differ = [] if point is None else settings_differ(measured_edit(point, detector.analysis_config().calibration),
                                                      dataclasses.asdict(config.edit))
    differ += [] if point is None else size_differs(point, tuple(image.shape[-2:]))
    started = time.perf_counter()
    anytime = None
    with step_observer(config.edit, args.rerun, "anomsynth-detect") as (on_step, recorder):
        if args.anytime:
            from anomsynth.explore.anytime import detect_anytime

            anytime = detect_anytime(detector, image, args.anytime, callback=on_step, exact=args.anytime_exact)
            detection = anytime.detection
        else:
            detection = detector.detect(image, callback=on_step)
    elapsed = time.perf_counter() - started
    out = Path(args.out)
    outside = detection.domain is not None and not detection.domain.in_domain
    write_outputs(out, image, detection.analysis, out_of_domain=outside)  # out of domain: the map PNGs marked
    if anytime is not None:
        write_anytime(out, anytime)
    save_image(detection.edited, out / "edited.png")
    if detection.domain is not None:  # the model has a domain calibration (the built-in one does)
        (out / "domain.json").write_text(json.dumps(detection.domain.to_dict(), indent=2) + "\n")
    if len(detection.seeds) > 1:
        write_samples(out, detection, args.sample_rule)
    flagged = None
    if threshold is not None:
        mask = detection.anomaly > threshold
        flagged = float(mask.mean())
        Image.fromarray(mask.astype(np.uint8) * 255).save(out / "mask.png")
    if recorder is not None:
        recorder.log_images(inputs=detection.input[None], edited=detection.edited[None])
        recorder.log_maps(anomaly=detection.anomaly, rgbdiff=detection.analysis.rgb_difference,
                          segments=detection.analysis.segment_ids, image=detection.input)
        for k, values in enumerate(detection.sample_maps if len(detection.seeds) > 1 else []):
            recorder.log_maps(anomaly=values, segments=detection.analysis.segment_ids, image=detection.input,
                              sample=k, batch=len(detection.seeds))
        recorder.close()
    (out / "detect.json").write_text(json.dumps({  # the settings read back by load_detect_settings
        **config.to_dict(), "input": str(args.input), "seeds": detection.seeds,
        "mean_std": float(detection.uncertainty.mean()),
        "timings": detection.timings, "seconds": elapsed, "max_side": args.max_side,
        "mask": {"threshold": threshold, "id_fpr": id_fpr, "chosen_by": chosen, "flagged": flagged,
                 "settings_differ": differ},  # the settings (edit, size) the ID rate was not measured with
        **({"anytime": {"steps_done": anytime.steps_done, "t": anytime.timesteps, "exact": anytime.exact,
                        "correlation_with_final": anytime.agreement(),
                        "mean": [float(m.mean()) for m in anytime.maps]}}
           if anytime is not None else {})}, indent=2, default=str) + "\n")
    print(f"anomaly map {detection.anomaly.shape[1]}x{detection.anomaly.shape[0]} in {elapsed:.1f} s -> {out}")
    if threshold is None:
        print(f"no mask.png: {no_point_reason(detector)}; give --threshold X for one")
    else:
        rate = "" if id_fpr is None else f", {format_fpr(id_fpr)} of the ID calibration pixels score above it"
        if differ and id_fpr is not None:
            rate += f"; measured with other settings, a guide only: {', '.join(differ)}"
        print(f"mask.png: {100 * flagged:.1f} % of the pixels flagged (score > {threshold:.4g}{rate})")
    if detection.domain is not None and not detection.domain.in_domain:
        print(f"*** OUT OF DOMAIN (score {detection.domain.score:.3g} > threshold {detection.domain.threshold:.3g}; "
              f"the map PNGs are marked): "
              f"{detection.domain.message}")
    return 0


def write_anytime(out: Path, anytime) -> None:
    from anomsynth.explore.figures import anytime_figure

    folder = out / "anytime"
    folder.mkdir(parents=True, exist_ok=True)
    for n, values in zip(anytime.steps_done, anytime.maps):
        np.save(folder / f"step_{n:03d}.npy", values.astype(np.float32))
    anytime_figure(anytime, out / "anytime.png")


def write_samples(out: Path, detection, rule: str = "mean") -> None:
    """N > 1 samples: ``uncertainty.npy``/``.png`` (per-pixel std of the maps), ``samples/`` every
    sample's edit and map, ``samples.png`` the panel."""
    from anomsynth import viz
    from anomsynth.explore.figures import samples_figure
    from anomsynth.explore.uncertainty import SamplesResult

    np.save(out / "uncertainty.npy", detection.uncertainty)
    viz.save_png(viz.heatmap(detection.uncertainty, vmin=0.0, cmap="viridis"), out / "uncertainty.png")
    output_folder(out / "samples")
    for k, (image, values) in enumerate(zip(detection.sample_edited, detection.sample_maps)):
        save_image(image, out / "samples" / f"edited_{k}.png")
        np.save(out / "samples" / f"anomaly_{k}.npy", values)
    samples_figure(SamplesResult.from_detection(detection, rule=rule), out / "samples.png")
