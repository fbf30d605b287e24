"""``python -m anomsynth edit INPUT [INPUT ...] -o OUTDIR``: similarity-guided editing."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from anomsynth.cli.common import add_edit_args, add_model_args, edit_config_from_args, model_from_args, step_observer
from anomsynth.diffusion.edit import edit_images, sample_batch
from anomsynth.imageio import load_image, save_image


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("edit", help="edit images toward the model's distribution",
                                   description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("inputs", nargs="+", metavar="INPUT", help="image files")
    parser.add_argument("-o", "--out", required=True, help="output folder")
    parser.add_argument("--rerun", default=None, metavar="FILE.rrd", help="record every reverse step to a Rerun file")
    add_model_args(parser)
    add_edit_args(parser, preset=False)
    # one edit per image unless asked (detect's default of 6 serves its mean map)
    parser.set_defaults(func=run, samples=1)


def output_paths(out: Path, inputs: list[Path], samples: int) -> list[list[Path]]:
    """edited.png for one input and one sample; otherwise <stem>/edited[-seedK].png."""
    if len(inputs) == 1 and samples == 1:
        return [[out / "edited.png"]]
    return [[out / path.stem / ("edited.png" if samples == 1 else f"edited-{k}.png") for k in range(samples)]
            for path in inputs]


def run(args: argparse.Namespace) -> int:
    inputs = [Path(p) for p in args.inputs]
    images = [load_image(p) for p in inputs]
    config = edit_config_from_args(args)
    denoiser = model_from_args(args)
    batch, seeds = sample_batch(images, [config.seed] * len(images), config.samples)
    started = time.perf_counter()
    with step_observer(config, args.rerun, "anomsynth-edit") as (on_step, recorder):
        result = edit_images(denoiser, batch, config, seeds, callback=on_step)
    elapsed = time.perf_counter() - started
    out = Path(args.out)
    paths = [p for group in output_paths(out, inputs, config.samples) for p in group]
    composites = []
    for path, edited, composite in zip(paths, result.edited, result.composites):
        save_image(edited, path)
        composites.append(path.with_name(path.stem + "_composite.png"))
        save_image(composite, composites[-1])
    if recorder is not None:
        recorder.log_images(inputs=result.inputs_model, edited=result.edited_model)
        recorder.close()
    summary = {
        "inputs": [str(p) for p in inputs],
        "outputs": [str(p) for p in paths],
        "composites": [str(p) for p in composites],
        "model": str(args.model),
        "settings": config.to_dict(),
        "cli_args": config.cli_args(),
        "seconds": round(elapsed, 3),
        "device": str(denoiser.device),
    }
    (out / "edit.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"wrote {len(paths)} edited image(s) to {out} in {elapsed:.1f} s")
    return 0
