"""``python -m anomsynth inpaint IMAGE --mask MASK -o OUTDIR``: what would the model put here?

The model re-synthesises the masked region (white / nonzero pixels of MASK) without being shown
it and keeps the rest of the image (RePaint-style DDIM, ``anomsynth/diffusion/inpaint.py``).
Writes ``inpainted.png`` (the input's size: the input outside the mask, the model's fill inside;
``inpainted-K.png`` for several samples), ``inpainted_model.png`` (the model's resolution),
``mask_model.png`` (the mask as the model used it) and ``inpaint.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import torch

from anomsynth.cli.common import add_model_args, model_from_args, output_folder
from anomsynth.diffusion.settings import MAX_SAMPLES
from anomsynth.diffusion.inpaint import InpaintConfig, inpaint_images
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import load_image, save_image


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("inpaint", help="re-synthesise a masked region (what would the model put here?)",
                                   description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("input", metavar="IMAGE", help="image file")
    parser.add_argument("--mask", required=True, help="mask image: nonzero = re-synthesise (any size; resized, nearest)")
    parser.add_argument("-o", "--out", required=True, help="output folder")
    defaults = InpaintConfig()
    parser.add_argument("--steps", type=int, default=defaults.steps, help="DDIM steps")
    parser.add_argument("--resample", type=int, default=defaults.resample,
                        help="RePaint resampling: each step done this many times (1: none)")
    parser.add_argument("--eta", type=float, default=defaults.eta, help="DDIM eta")
    parser.add_argument("--t-start", type=int, default=None, help="start the mask from the input noised to t (default: pure noise)")
    parser.add_argument("--seed", type=int, default=defaults.seed, help="seed of the first sample")
    parser.add_argument("--samples", type=int, default=1, help="fills, seeds seed .. seed + N - 1")
    parser.add_argument("--dilate", type=int, default=1, help="grow the mask by this many model pixels")
    add_model_args(parser)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from anomsynth.cli.sweep import load_mask

    if not 1 <= args.samples <= MAX_SAMPLES:
        raise AnomsynthError(f"--samples must be between 1 and {MAX_SAMPLES}, got {args.samples}")
    image = load_image(args.input)
    mask = torch.from_numpy(load_mask(args.mask, tuple(image.shape[-2:])))
    if not mask.any():
        raise AnomsynthError(f"mask {args.mask} is empty: nothing to inpaint (nonzero pixels are re-synthesised)")
    config = InpaintConfig(steps=args.steps, resample=args.resample, eta=args.eta, t_start=args.t_start, seed=args.seed)
    config.validate()
    denoiser = model_from_args(args)
    seeds = [args.seed + k for k in range(args.samples)]
    result = inpaint_images(denoiser, [image] * args.samples, [mask] * args.samples, config, seeds, dilate=args.dilate)
    out = output_folder(args.out)
    names = ["inpainted.png"] if args.samples == 1 else [f"inpainted-{k}.png" for k in range(args.samples)]
    for name, filled in zip(names, result.inpainted):
        save_image(filled, out / name)
    save_image(result.inpainted_model[0], out / "inpainted_model.png")
    save_image(result.masks_model[0].expand(3, -1, -1), out / "mask_model.png")
    summary = {"input": str(args.input), "mask": str(args.mask), "outputs": names, "model": str(args.model),
               "settings": dataclasses.asdict(config), "seeds": seeds, "dilate": args.dilate,
               "masked_fraction": float(mask.float().mean()), "seconds": round(result.seconds, 3)}
    (out / "inpaint.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"inpainted {100 * summary['masked_fraction']:.1f}% of {args.input} ({args.samples} sample(s)) "
          f"into {out} in {result.seconds:.1f} s")
    return 0
