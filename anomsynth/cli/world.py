"""``python -m anomsynth world OUTDIR``: write a procedural off-road dataset in RUGD's layout."""

from __future__ import annotations

import argparse
import re

from anomsynth.errors import AnomsynthError

MIN_SIDE = 16


def parse_size(text: str) -> tuple[int, int]:
    """``"HxW"`` (e.g. ``64x80``) -> (H, W); AnomsynthError for anything else or sides < 16."""
    match = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text or "")
    if not match:
        raise AnomsynthError(f"size must look like HxW, e.g. 64x80; got {text!r}")
    height, width = int(match.group(1)), int(match.group(2))
    if min(height, width) < MIN_SIDE:
        raise AnomsynthError(f"size {height}x{width} is too small; each side must be at least {MIN_SIDE}")
    return height, width


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("world", help="write a procedural off-road dataset (RUGD layout)",
                                   description=__doc__)
    parser.add_argument("out_dir", metavar="OUTDIR", help="folder to write")
    parser.add_argument("--n-train", type=int, default=1000, help="ID training frames (default 1000)")
    parser.add_argument("--n-test", type=int, default=100, help="ID test frames and OOD frames, each (default 100)")
    parser.add_argument("--n-val", type=int, default=None, help="ID validation frames (default n_train / 20)")
    parser.add_argument("--size", default="64x80", help="frame size HxW (default 64x80)")
    parser.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    parser.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    parser.add_argument("--min-anomaly-pixels", type=int, default=30,
                        help="each OOD frame has an anomaly of at least this many pixels (default 30)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from anomsynth.world.dataset import write_world_dataset

    size = parse_size(args.size)
    summary = write_world_dataset(args.out_dir, args.n_train, args.n_test, size=size, seed=args.seed,
                                  n_val=args.n_val, workers=args.workers, progress=not args.no_progress,
                                  min_anomaly_pixels=args.min_anomaly_pixels)
    scenes = summary["scenes"]
    print(
        f"Wrote {summary['n_images']} frames of {size[0]}x{size[1]} to {args.out_dir} in "
        f"{summary['seconds']:.1f} s (seed {args.seed}): {scenes['world-train']} train, "
        f"{scenes['world-val']} val, {scenes['world-test']} ID test and {scenes['world-ood']} OOD frames "
        f"with {summary['n_anomalies']} anomalies; RUGD layout with colour annotations, clean twins in "
        f"{summary['clean_twins']['images']}/, manifest world.json."
    )
    return 0
