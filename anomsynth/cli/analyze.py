"""``python -m anomsynth analyze INPUT EDITED -o OUTDIR``: anomaly map from an image and its edit.

Writes ``anomaly.npy`` (float32, the input's H x W), ``anomaly.png`` (heatmap), ``overlay.png``
(heatmap on the input), ``tsne.png`` (input and edited feature embeddings side by side),
``segments.png`` (segment boundaries on the input) and ``rgbdiff.png``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from anomsynth.analysis.analyze import Analyzer
from anomsynth.analysis.analyzer_config import FUSED, AnalyzerConfig
from anomsynth.analysis.fusion import calibration_path
from anomsynth.cli.common import (
    add_analysis_args,
    add_device_arg,
    analyzer_config_from_args,
    output_folder,
)
from anomsynth.devices import resolve_device
from anomsynth.imageio import load_image


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("analyze", help="anomaly map from an input image and its edit",
                              description=__doc__.splitlines()[0])
    p.add_argument("input", help="input image file")
    p.add_argument("edited", help="edited image file (any size; resized to the input)")
    p.add_argument("-o", "--outdir", required=True, help="output folder")
    add_analysis_args(p)
    add_device_arg(p)
    p.set_defaults(func=run)


def write_outputs(out: Path, image, result, out_of_domain: bool = False) -> None:
    """anomaly.npy/png, overlay.png, segments.png, rgbdiff.png, tsne.png, timings.json;
    ``out_of_domain``: the map PNGs carry the mark burned in (:func:`anomsynth.viz.mark`)."""
    from anomsynth import viz

    def maybe_marked(picture):
        return viz.mark(picture) if out_of_domain else picture

    output_folder(out)
    np.save(out / "anomaly.npy", result.anomaly.astype(np.float32))
    heat = viz.heatmap(result.anomaly)
    viz.save_png(maybe_marked(heat), out / "anomaly.png")
    viz.save_png(maybe_marked(viz.overlay(image, heat)), out / "overlay.png")
    viz.save_png(viz.segment_boundaries(image, result.segment_ids), out / "segments.png")
    viz.save_png(maybe_marked(viz.heatmap(result.rgb_difference, vmin=0.0)), out / "rgbdiff.png")
    if result.embedding_input is not None:
        h, w = image.shape[-2:]
        scale = max(1, round(min(h, w) / min(result.embedding_input.shape[:2])))
        size = (result.embedding_input.shape[0] * scale, result.embedding_input.shape[1] * scale)
        panels = [viz.resize_nearest(e, size) for e in (result.embedding_input, result.embedding_edited)]
        viz.save_png(maybe_marked(viz.side_by_side(*panels)), out / "tsne.png")
    (out / "timings.json").write_text(json.dumps(result.timings, indent=1))


def run(args: argparse.Namespace) -> int:
    image = load_image(args.input)
    edited = load_image(args.edited)
    config = analyzer_config_from_args(args, str(resolve_device(args.device)))
    if config.features == FUSED and config.calibration is None:
        found = calibration_path(args.weights or "default")
        config = AnalyzerConfig(**{**config.__dict__, "calibration": None if found is None else str(found)})
    result = Analyzer(config)(image, edited)
    out = Path(args.outdir)
    write_outputs(out, image, result)
    total = sum(result.timings.values())
    print(f"anomaly map {result.anomaly.shape[1]}x{result.anomaly.shape[0]} "
          f"(max {result.anomaly.max():.3f}) in {total:.1f} s -> {out}")
    return 0
