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
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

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
from anomsynth.imageio import load_image, save_image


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
    add_model_args(parser)
    add_edit_args(parser)
    add_analysis_args(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.anytime < 0:
        raise AnomsynthError(f"--anytime must be at least 1, got {args.anytime}")
    image = load_image(args.input)
    detector = detector_from_args(args)
    config = detector.config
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
    write_outputs(out, image, detection.analysis)
    if anytime is not None:
        write_anytime(out, anytime)
    save_image(detection.edited, out / "edited.png")
    if detection.domain is not None:  # the model has a domain calibration (the built-in one does)
        (out / "domain.json").write_text(json.dumps(detection.domain.to_dict(), indent=2) + "\n")
    if len(detection.seeds) > 1:
        write_samples(out, detection, args.sample_rule)
    if recorder is not None:
        recorder.log_images(inputs=detection.input[None], edited=detection.edited[None])
        recorder.log_maps(anomaly=detection.anomaly, rgbdiff=detection.analysis.rgb_difference,
                          segments=detection.analysis.segment_ids, image=detection.input)
        for k, values in enumerate(detection.sample_maps if len(detection.seeds) > 1 else []):
            recorder.log_maps(anomaly=values, segments=detection.analysis.segment_ids, image=detection.input,
                              sample=k, batch=len(detection.seeds))
        recorder.close()
    (out / "detect.json").write_text(json.dumps({
        "input": str(args.input), "model": str(args.model), "edit": asdict(config.edit), "seeds": detection.seeds,
        "mean_std": float(detection.uncertainty.mean()),
        "analysis": {k: v for k, v in asdict(config.analysis).items() if k != "sam_settings"},
        "timings": detection.timings, "seconds": elapsed,
        **({"anytime": {"steps_done": anytime.steps_done, "t": anytime.timesteps, "exact": anytime.exact,
                        "correlation_with_final": anytime.agreement(),
                        "mean": [float(m.mean()) for m in anytime.maps]}}
           if anytime is not None else {})}, indent=2, default=str) + "\n")
    print(f"anomaly map {detection.anomaly.shape[1]}x{detection.anomaly.shape[0]} in {elapsed:.1f} s -> {out}")
    if detection.domain is not None and not detection.domain.in_domain:
        print(f"*** OUT OF DOMAIN (score {detection.domain.score:.1f} > threshold {detection.domain.threshold:.1f}): "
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
