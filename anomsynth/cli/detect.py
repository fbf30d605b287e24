"""``python -m anomsynth detect INPUT -o OUTDIR``: edit + analyze in one call (the whole method).

Defaults: the built-in model, reverse timestep matching, the model's own (unet) features, JBU,
superpixel segments; nothing is downloaded. Writes ``edited.png`` and the analysis outputs.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path

from anomsynth.cli.analyze import add_analysis_args, analyzer_config_from_args, write_outputs
from anomsynth.cli.common import add_edit_args, add_model_args, edit_config_from_args, model_from_args, step_observer
from anomsynth.imageio import load_image, save_image
from anomsynth.pipeline import Detector, DetectorConfig


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("detect", help="edit and analyze: input image -> anomaly map",
                                   description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("input", metavar="INPUT")
    parser.add_argument("-o", "--out", required=True, help="output folder")
    parser.add_argument("--rerun", default=None, metavar="FILE.rrd", help="record every reverse step to a Rerun file")
    add_model_args(parser)
    add_edit_args(parser)
    add_analysis_args(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    image = load_image(args.input)
    denoiser = model_from_args(args)
    config = DetectorConfig(model=args.model, edit=edit_config_from_args(args),
                            analysis=analyzer_config_from_args(args, str(denoiser.device)), device=str(denoiser.device))
    detector = Detector(config, denoiser=denoiser)
    started = time.perf_counter()
    with step_observer(config.edit, args.rerun, "anomsynth-detect") as (on_step, recorder):
        detection = detector.detect(image, callback=on_step)
    elapsed = time.perf_counter() - started
    out = Path(args.out)
    write_outputs(out, image, detection.analysis)
    save_image(detection.edited, out / "edited.png")
    if recorder is not None:
        recorder.log_images(inputs=detection.input[None], edited=detection.edited[None])
        recorder.log_maps(anomaly=detection.anomaly, rgbdiff=detection.analysis.rgb_difference,
                          segments=detection.analysis.segment_ids)
        recorder.close()
    (out / "detect.json").write_text(json.dumps({
        "input": str(args.input), "model": str(args.model), "edit": asdict(config.edit),
        "analysis": {k: v for k, v in asdict(config.analysis).items() if k != "sam_settings"},
        "timings": detection.timings, "seconds": elapsed}, indent=2, default=str) + "\n")
    print(f"anomaly map {detection.anomaly.shape[1]}x{detection.anomaly.shape[0]} in {elapsed:.1f} s -> {out}")
    return 0
