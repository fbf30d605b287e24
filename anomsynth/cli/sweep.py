"""``python -m anomsynth sweep INPUT -o OUTDIR --strengths 3e3,1e4,3e4 --t-starts 0,500,800
[--mask MASK.png]``: one edit per (strength, t_start) cell, the same seed, the same analysis.

``--t-starts none`` (or ``0``, as on the page) means from pure noise at T; otherwise the input is
noised to that t (paper units 1..T); the outputs name pure noise 0 (``t0``, ``"t_start": 0``).
Writes ``sweep.png`` (rows: strengths, columns: starts; each cell its edit and its map on one
shared colour scale), ``sweep.json`` (per cell: the map's and the RGB change's mean, inside
and outside the mask, and the map's average precision against the mask when one is given) and
``cells/s<strength>_t<start>/`` (edited.png, anomaly.npy). The mask: any image, non-zero =
anomalous, resized to the input (nearest).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from anomsynth.cli.common import add_analysis_args, add_edit_args, add_model_args, detector_from_args, output_folder
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import load_image, save_image


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("sweep", help="edits and maps over strength x start", description=__doc__,
                                   formatter_class=argparse.RawDescriptionHelpFormatter, conflict_handler="resolve")
    parser.add_argument("input", metavar="INPUT")
    parser.add_argument("-o", "--out", required=True, help="output folder")
    parser.add_argument("--strengths", default="3e3,1e4,3e4", help="comma-separated strengths (authors' scale)")
    parser.add_argument("--t-starts", default="0,500,800",
                        help="comma-separated starts in paper t; none or 0 = from pure noise")
    parser.add_argument("--mask", default=None, help="ground-truth mask image (non-zero = anomalous)")
    add_model_args(parser)
    add_edit_args(parser)
    parser.add_argument("--strength", type=float, default=1e4, help=argparse.SUPPRESS)  # --strengths instead
    parser.add_argument("--t-start", type=int, default=None, help=argparse.SUPPRESS)  # --t-starts instead
    add_analysis_args(parser)
    parser.set_defaults(func=run, embedding="none")


def load_mask(path: str, size: tuple[int, int]) -> np.ndarray:
    """A mask file -> (H, W) bool at ``size`` (nearest)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as mask:
            values = np.asarray(mask.convert("L").resize((size[1], size[0]), Image.NEAREST))
    except (OSError, UnidentifiedImageError) as error:
        raise AnomsynthError(f"cannot read mask {path} ({error.__class__.__name__})") from None
    return values > 0


def parse_t_starts(text: str) -> list[int | None]:
    """``"none,0,500"`` -> ``[None, None, 500]``: the library's None for pure noise (0 is the page's)."""
    from anomsynth.explore.sweep import parse_numbers

    words = [w.strip().lower() for w in text.split(",") if w.strip()]
    numbers = parse_numbers(",".join("0" if w == "none" else w for w in words), int, "--t-starts")
    return [t or None for t in numbers]


def shown_t(t_start: int | None) -> int:
    """The output's name of a start: 0 for pure noise."""
    return 0 if t_start is None else t_start


def run(args: argparse.Namespace) -> int:
    from anomsynth.explore.figures import sweep_figure
    from anomsynth.explore.sweep import parse_numbers, sweep

    strengths = parse_numbers(args.strengths, float, "--strengths")
    t_starts = parse_t_starts(args.t_starts)
    image = load_image(args.input)
    mask = load_mask(args.mask, tuple(image.shape[-2:])) if args.mask else None
    detector = detector_from_args(args, guidance=args.guidance)
    started = time.perf_counter()
    result = sweep(detector, image, strengths, t_starts, mask=mask, seed=args.seed)
    elapsed = time.perf_counter() - started
    out = output_folder(args.out)
    for cell in result.cells:
        folder = out / "cells" / f"s{cell.strength:g}_t{shown_t(cell.t_start)}"
        save_image(cell.edited, folder / "edited.png")
        np.save(folder / "anomaly.npy", cell.anomaly)
    sweep_figure(result, out / "sweep.png")
    summary = result.summary()
    summary["t_starts"] = [shown_t(t) for t in summary["t_starts"]]
    for cell in summary["cells"]:
        cell["t_start"] = shown_t(cell["t_start"])
    summary = {"input": str(args.input), "model": str(args.model), "guidance": args.guidance, **summary,
               "t_start_0_means": "from pure noise at T", "seconds": elapsed}
    (out / "sweep.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(f"{len(result.cells)} cells in {elapsed:.1f} s -> {out}")
    return 0
