"""``python -m anomsynth calibrate DATA -o calibration.json``: the null of each fused feature space.

DATA holds *in-distribution* images: a folder of images, or a world dataset (its validation
scene ``world-val`` is used). Each is edited with the given settings and analysed; the median and
99th percentile of every fused space's raw scores are written to a calibration file, and a content
null (the score expected of ID content like each pixel's, ``--content-pixels``) beside it. Put it beside
the model as ``calibration.json`` (then ``detect`` and the app use it) or pass ``--calibration``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from tqdm.auto import tqdm

from anomsynth.cli.common import add_analysis_args, add_edit_args, add_model_args, detector_from_args
from anomsynth.errors import AnomsynthError
from anomsynth.pipeline import calibrate


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("calibrate", help="null statistics of the fused feature spaces from ID images",
                                   description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("data", metavar="DATA", help="folder of in-distribution images, or a world dataset root")
    parser.add_argument("-o", "--out", required=True, metavar="FILE", help="calibration JSON to write")
    parser.add_argument("--n", type=int, default=80, help="number of images (evenly spaced)")
    parser.add_argument("--content-pixels", type=int, default=30000, metavar="N",
                        help="null pixels kept for the content null (0: only the global medians)")
    parser.add_argument("--neighbours", type=int, default=16, help="nearest null pixels averaged by the content null")
    add_model_args(parser)
    add_edit_args(parser, preset=False)
    add_analysis_args(parser)
    parser.set_defaults(func=run)


def in_distribution_images(root: Path, n: int) -> list[Path]:
    """``n`` evenly spaced image files: a world's ``world-val`` scene, or any folder's images."""
    from anomsynth.data.world import VAL_SCENE, is_world
    from anomsynth.diffusion.train import find_images

    folder = root / "RUGD_frames-with-annotations" / VAL_SCENE if is_world(root) else root
    files = find_images(folder)
    if n < 1:
        raise AnomsynthError(f"--n must be at least 1, got {n}")
    step = max(1, len(files) // n)
    return files[::step][:n]


def run(args: argparse.Namespace) -> int:
    if args.features != "fused":
        raise AnomsynthError("calibration is for --features fused (a single space needs none)")
    if args.content_pixels < 0 or args.neighbours < 1:
        raise AnomsynthError("--content-pixels must be >= 0 and --neighbours >= 1")
    detector = detector_from_args(args)
    files = in_distribution_images(Path(args.data), args.n)
    bar = tqdm(total=len(files), desc="calibrating")
    calibration = calibrate(detector, files, callback=lambda done, total: bar.update(1),
                            source={"data": str(args.data), "model": str(args.model)},
                            content_pixels=args.content_pixels, neighbours=args.neighbours)
    bar.close()
    path = calibration.save(args.out)
    print(
        ", ".join(f"{k}: median {v.median:.4g}, q99 {v.q99:.4g}" for k, v in calibration.spaces.items()) + f" -> {path}"
    )
    return 0
