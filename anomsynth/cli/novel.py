"""``python -m anomsynth novel OUTDIR``: anomalies of kinds the world never makes, in world scenes.

Writes two world-layout datasets, OUTDIR/novel-val (to choose defaults) and OUTDIR/novel-test (to
report), each with its novel frames in scene world-ood, clean twins and ID frames in world-train;
evaluate one with ``python -m anomsynth eval --dataset world --root OUTDIR/novel-test ...``.
"""

from __future__ import annotations

import argparse

from anomsynth.cli.world import parse_size


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("novel", help="write novel-anomaly val/test sets (world layout)",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out_dir", metavar="OUTDIR", help="folder to write")
    parser.add_argument("--n-val", type=int, default=100, help="novel validation frames (default 100)")
    parser.add_argument("--n-test", type=int, default=100, help="novel test frames (default 100)")
    parser.add_argument("--n-id", type=int, default=200,
                        help="ID frames in each split's world-train scene, for class frequencies (default 200)")
    parser.add_argument("--size", default="64x80", help="frame size HxW (default 64x80)")
    parser.add_argument("--seed", type=int, default=0, help="dataset seed (default 0)")
    parser.add_argument("--workers", type=int, default=2, help="processes (default 2); output is the same for any")
    parser.add_argument("--min-object-pixels", type=int, default=None,
                        help="every object shows at least this many pixels (default 20 at 64x80, scaled by area)")
    parser.add_argument("--sample-grid", metavar="PNG", default=None,
                        help="also write a grid with one outlined example per kind (at --size, from --seed)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from anomsynth.world.novel_dataset import write_novel_dataset

    size = parse_size(args.size)
    summary = write_novel_dataset(args.out_dir, args.n_val, args.n_test, size=size, seed=args.seed, n_id=args.n_id,
                                  workers=args.workers, min_object_pixels=args.min_object_pixels,
                                  progress=not args.no_progress)
    if args.sample_grid:
        from anomsynth.world.novel_grid import save_kind_grid

        save_kind_grid(args.sample_grid, size=size, seed=args.seed)
        print(f"Sample grid: {args.sample_grid}")
    parts = [f"{split}: {info['scenes']['world-ood']} frames with {info['n_anomalies']} objects"
             for split, info in summary["splits"].items()]
    print(f"Wrote {size[0]}x{size[1]} novel-anomaly sets to {args.out_dir} in {summary['seconds']:.1f} s "
          f"(seed {args.seed}; {len(summary['kinds'])} kinds): {'; '.join(parts)}; {args.n_id} ID frames each. "
          f"Evaluate with: python -m anomsynth eval --dataset world --root {args.out_dir}/novel-test -o OUT")
    return 0
