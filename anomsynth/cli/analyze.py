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

from anomsynth.analysis.analyze import COMPARE_AT, FUSED, NULLS, SAMPLE_RULES, SEGMENTERS, Analyzer, AnalyzerConfig
from anomsynth.analysis.fusion import FUSION_RULES, calibration_path
from anomsynth.analysis.segments import SAM_KINDS, SamSettings
from anomsynth.analysis.upsample import UPSAMPLERS
from anomsynth.cli.common import output_folder
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import load_image

DEFAULTS = AnalyzerConfig()


def add_analysis_args(p: argparse.ArgumentParser) -> None:
    """Options of the analysis half (shared with ``detect``); defaults are AnalyzerConfig's."""
    g = p.add_argument_group("analysis")
    g.add_argument("--features", default=DEFAULTS.features,
                   help="feature space: fused (default: the --fusion spaces, calibrated and combined), or one of "
                        "lab, texture, unet, rgb, ssim, maskclip, clip, dinov2, dino, vit, resnet")
    g.add_argument("--fusion", default=",".join(DEFAULTS.fusion), help="spaces fused by --features fused")
    g.add_argument("--fusion-rule", choices=FUSION_RULES, default=DEFAULTS.fusion_rule)
    g.add_argument("--calibration", default=None, metavar="FILE",
                   help="null statistics per space (default: calibration.json beside the model; else each image by itself)")
    g.add_argument("--null", choices=NULLS, default=DEFAULTS.null,
                   help="content: subtract the score expected of ID content like each pixel's (the calibration's "
                        "content null, where it has one); global: the calibration's median")
    g.add_argument("--compare-at", choices=COMPARE_AT, default=DEFAULTS.compare_at,
                   help="edit: compare both images at the edit's resolution; input: the edit upscaled to the input")
    g.add_argument("--weights", help="weights for the feature network (for unet: a model spec, default the built-in)")
    g.add_argument("--upsample", choices=UPSAMPLERS, default=DEFAULTS.upsample,
                   help="bilateral: parameter-free joint bilateral filter; jbu: FeatUp's learned JBU (--jbu-checkpoint)")
    g.add_argument("--jbu-checkpoint", help="FeatUp JBU-stack state dict (needed by --upsample jbu)")
    g.add_argument("--upsample-rank", type=int, default=None,
                   help="upsample only the top-R feature directions (approximate; ~C/R x faster JBU)")
    g.add_argument("--segments", choices=SEGMENTERS, default="superpixel")
    g.add_argument("--sam-checkpoint", help="SAM checkpoint file (for --segments sam)")
    g.add_argument("--sam-kind", choices=SAM_KINDS, default="vit_b")
    g.add_argument("--sam-points", type=int, default=16, help="SAM points per side (default 16)")
    g.add_argument("--superpixels", type=int, default=None, help="number of superpixels (default: by image size)")
    g.add_argument("--superpixel-scales", default=",".join(f"{x:g}" for x in DEFAULTS.superpixel_scales),
                   help="the map is the mean of the segment means of superpixels at these multiples of --superpixels "
                        "(1: one segmentation)")
    g.add_argument("--superpixel-compactness", type=float, default=DEFAULTS.superpixel_compactness,
                   help="SLIC compactness: lower makes superpixels follow colour edges, higher makes them square")
    g.add_argument("--min-segment-area", type=int, default=None, help="drop smaller segments (default: by image size)")
    g.add_argument("--sample-rule", choices=tuple(SAMPLE_RULES), default=DEFAULTS.sample_rule,
                   help="how the raw maps of several edits (--samples) combine: mean; median; trimmed (without the "
                        "lowest and highest); min (changed in every edit); lcb (mean - std over the edits)")
    g.add_argument("--embedding", choices=("tsne", "pca", "none"), default="tsne")


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("analyze", help="anomaly map from an input image and its edit",
                              description=__doc__.splitlines()[0])
    p.add_argument("input", help="input image file")
    p.add_argument("edited", help="edited image file (any size; resized to the input)")
    p.add_argument("-o", "--outdir", required=True, help="output folder")
    add_analysis_args(p)
    p.add_argument("--device", default="cpu")
    p.set_defaults(func=run)


def superpixel_scales(text: str) -> tuple[float, ...]:
    """``"0.5,1,2,4"`` -> ``(0.5, 1.0, 2.0, 4.0)``; one clear error otherwise."""
    try:
        scales = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise AnomsynthError(f"--superpixel-scales takes numbers joined by commas, got {text!r}") from None
    if not scales:
        raise AnomsynthError("--superpixel-scales needs at least one number")
    return scales


def analyzer_config_from_args(args: argparse.Namespace, device: str) -> AnalyzerConfig:
    fusion = tuple(name.strip() for name in args.fusion.split(",") if name.strip())
    return AnalyzerConfig(
        features=args.features, fusion=fusion, fusion_rule=args.fusion_rule, calibration=args.calibration, null=args.null,
        compare_at=args.compare_at, weights=args.weights, upsample=args.upsample,
        jbu_checkpoint=args.jbu_checkpoint, segments=args.segments,
        sam_checkpoint=args.sam_checkpoint, sam_kind=args.sam_kind,
        sam_settings=SamSettings(points_per_side=args.sam_points),
        superpixels=args.superpixels, superpixel_scales=superpixel_scales(args.superpixel_scales),
        superpixel_compactness=args.superpixel_compactness, sample_rule=args.sample_rule,
        min_segment_area=args.min_segment_area, upsample_rank=args.upsample_rank, embedding=args.embedding,
        device=device)


def write_outputs(out: Path, image, result) -> None:
    """anomaly.npy/png, overlay.png, segments.png, rgbdiff.png, tsne.png, timings.json."""
    from anomsynth import viz

    output_folder(out)
    np.save(out / "anomaly.npy", result.anomaly.astype(np.float32))
    heat = viz.heatmap(result.anomaly)
    viz.save_png(heat, out / "anomaly.png")
    viz.save_png(viz.overlay(image, heat), out / "overlay.png")
    viz.save_png(viz.segment_boundaries(image, result.segment_ids), out / "segments.png")
    viz.save_png(viz.heatmap(result.rgb_difference, vmin=0.0), out / "rgbdiff.png")
    if result.embedding_input is not None:
        h, w = image.shape[-2:]
        scale = max(1, round(min(h, w) / min(result.embedding_input.shape[:2])))
        size = (result.embedding_input.shape[0] * scale, result.embedding_input.shape[1] * scale)
        panels = [viz.resize_nearest(e, size) for e in (result.embedding_input, result.embedding_edited)]
        viz.save_png(viz.side_by_side(*panels), out / "tsne.png")
    (out / "timings.json").write_text(json.dumps(result.timings, indent=1))


def run(args: argparse.Namespace) -> int:
    image = load_image(args.input)
    edited = load_image(args.edited)
    config = analyzer_config_from_args(args, args.device)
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
