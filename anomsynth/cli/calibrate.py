"""``python -m anomsynth calibrate DATA -o calibration.json``: the null of each fused feature space.

DATA holds *in-distribution* images: a folder of images, or a world dataset (its validation
scene ``world-val`` is used). Each is edited with the given settings and analysed; the median and
99th percentile of every fused space's raw scores are written to a calibration file, and a content
null (the score expected of ID content like each pixel's, ``--content-pixels``) beside it. Put it beside
the model as ``calibration.json`` (then ``detect`` and the app use it) or pass ``--calibration``.

The file also holds the *operating point*: the final anomaly maps of the same images, analysed with
the new calibration, summarised as the score above which 1 % (5 %) of their pixels lie and 1001
quantiles (``detect``'s ``mask.png`` and the app's threshold start at the 1 % score).
``--operating-point-only`` keeps the null statistics of the existing file ``-o`` and only measures
its operating point on DATA (the maps with that calibration, as ``detect`` makes them).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from tqdm.auto import tqdm

from anomsynth.cli.common import add_analysis_args, add_edit_args, add_model_args, detector_from_args
from anomsynth.errors import AnomsynthError
from anomsynth.pipeline import calibrate, operating_point


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("calibrate", help="null statistics of the fused feature spaces from ID images",
                                   description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("data", metavar="DATA", help="folder of in-distribution images, or a world dataset root")
    parser.add_argument("-o", "--out", required=True, metavar="FILE", help="calibration JSON to write")
    parser.add_argument("--n", type=int, default=80, help="number of images (evenly spaced)")
    parser.add_argument("--content-pixels", type=int, default=30000, metavar="N",
                        help="null pixels kept for the content null (0: only the global medians)")
    parser.add_argument("--operating-point-only", action="store_true",
                        help="keep the calibration in the existing file -o and only add its operating point")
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
    if args.operating_point_only:
        return add_operating_point(args)
    detector = detector_from_args(args)
    files = in_distribution_images(Path(args.data), args.n)
    bar = tqdm(total=len(files), desc="calibrating")
    calibration = calibrate(detector, files, callback=lambda done, total: bar.update(1),
                            source={"data": str(args.data), "model": str(args.model)},
                            content_pixels=args.content_pixels, neighbours=args.neighbours)
    bar.close()
    calibration.operating_point = dataclasses.replace(
        calibration.operating_point, source={**calibration.operating_point.source, "data": str(args.data),
                                             "edit": dataclasses.asdict(detector.config.edit)})
    path = calibration.save(args.out)
    print(
        ", ".join(f"{k}: median {v.median:.4g}, q99 {v.q99:.4g}" for k, v in calibration.spaces.items()) + f" -> {path}"
    )
    print(describe(calibration.operating_point))
    return 0


def describe(point) -> str:
    return (f"operating point over {point.pixels} pixels of {point.id_images} ID images: "
            + ", ".join(f"score {v:.4g} at {100 * float(k):g} % pixel FPR" for k, v in point.thresholds.items()))


def add_operating_point(args: argparse.Namespace) -> int:
    """``--operating-point-only``: the maps of DATA with the calibration in ``-o`` -> its operating point."""
    from anomsynth.analysis.fusion import save_operating_point

    out = Path(args.out)
    if not out.is_file():
        raise AnomsynthError(f"--operating-point-only adds to an existing calibration file; there is no {out}")
    if args.calibration is not None and Path(args.calibration).resolve() != out.resolve():
        raise AnomsynthError("--operating-point-only measures the calibration it writes to: give it as -o only")
    args.calibration = str(out)
    detector = detector_from_args(args)
    files = in_distribution_images(Path(args.data), args.n)
    bar = tqdm(total=len(files), desc="operating point")
    point = operating_point(detector, files, callback=lambda done, total: bar.update(1))
    bar.close()
    point = dataclasses.replace(point, source={**point.source, "data": str(args.data),
                                               "edit": dataclasses.asdict(detector.config.edit)})
    save_operating_point(out, point)
    print(describe(point) + f" -> {out}")
    return 0
