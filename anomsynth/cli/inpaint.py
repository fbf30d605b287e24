"""``python -m anomsynth inpaint IMAGE --mask MASK -o OUTDIR``: what would the model put here?

The model re-synthesises the masked region (white / nonzero pixels of MASK) without being shown
it and keeps the rest of the image (RePaint-style DDIM, ``anomsynth/diffusion/inpaint.py``).
MASK may also be an anomaly map ``.npy`` (``detect``'s ``anomaly.npy``): the pixels at or above
``--threshold`` (default: half the map's maximum, as the app's) are inpainted.
Writes ``inpainted.png`` (the input's size: the input outside the mask, the model's fill inside;
``inpainted-K.png`` for several samples), ``inpainted_model.png`` (the model's resolution),
``mask_model.png`` (the mask as the model used it) and ``inpaint.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np
import torch
import torch.nn.functional as F

from anomsynth.analysis.score import flag_threshold
from anomsynth.cli.common import add_model_args, model_from_args, output_folder
from anomsynth.diffusion.edit_config import check_samples
from anomsynth.diffusion.inpaint import InpaintConfig, inpaint_images
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import load_image, save_image


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("inpaint", help="re-synthesise a masked region (what would the model put here?)",
                                   description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("input", metavar="IMAGE", help="image file")
    parser.add_argument("--mask", required=True,
                        help="mask image (nonzero = re-synthesise; any size, resized nearest), or an anomaly map .npy")
    parser.add_argument("--threshold", type=float, default=None,
                        help="for a .npy map: inpaint the pixels >= this (default: half the map's maximum)")
    parser.add_argument("-o", "--out", required=True, help="output folder")
    defaults = InpaintConfig()
    parser.add_argument("--steps", type=int, default=defaults.steps, help="DDIM steps")
    parser.add_argument("--resample", type=int, default=defaults.resample,
                        help="RePaint resampling: each step done this many times (1: none)")
    parser.add_argument("--eta", type=float, default=defaults.eta, help="DDIM eta")
    parser.add_argument(
        "--t-start", type=int, default=None, help="start the mask from the input noised to t (default: pure noise)"
    )
    parser.add_argument("--seed", type=int, default=defaults.seed, help="seed of the first sample")
    parser.add_argument("--samples", type=int, default=1, help="fills, seeds seed .. seed + N - 1")
    parser.add_argument("--dilate", type=int, default=1, help="grow the mask by this many model pixels")
    add_model_args(parser)
    parser.set_defaults(func=run)


def mask_from_map(path: str, size: tuple[int, int], threshold: float | None) -> tuple[np.ndarray, float]:
    """An anomaly map .npy (H, W) -> ((H, W) bool at ``size``: map >= threshold, the threshold used)."""
    try:
        values = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as error:
        raise AnomsynthError(f"cannot read anomaly map {path} ({error.__class__.__name__})") from None
    if values.ndim != 2 or not np.issubdtype(values.dtype, np.number) or not np.isfinite(values).all():
        raise AnomsynthError(f"anomaly map {path} must be a finite (H, W) array, got {values.dtype} {values.shape}")
    threshold = flag_threshold(values) if threshold is None else float(threshold)
    mask = torch.from_numpy(np.ascontiguousarray(values >= threshold).astype(np.float32))[None, None]
    return F.interpolate(mask, size=size, mode="nearest")[0, 0].numpy() > 0, threshold


def run(args: argparse.Namespace) -> int:
    from anomsynth.cli.sweep import load_mask

    check_samples(args.samples, "--samples")
    image = load_image(args.input)
    size = tuple(image.shape[-2:])
    threshold = None
    if str(args.mask).endswith(".npy"):
        mask, threshold = mask_from_map(args.mask, size, args.threshold)
    elif args.threshold is not None:
        raise AnomsynthError("--threshold applies to an anomaly map .npy; a mask image is used as it is")
    else:
        mask = load_mask(args.mask, size)
    mask = torch.from_numpy(mask)
    if not mask.any():
        raise AnomsynthError(f"mask {args.mask} is empty: nothing to inpaint"
                             + ("" if threshold is None else f" (no pixel >= threshold {threshold:.4g})"))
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
    summary = {"input": str(args.input), "mask": str(args.mask), "threshold": threshold, "outputs": names,
               "model": str(args.model),
               "settings": dataclasses.asdict(config), "seeds": seeds, "dilate": args.dilate,
               "masked_fraction": float(mask.float().mean()), "seconds": round(result.seconds, 3)}
    (out / "inpaint.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"inpainted {100 * summary['masked_fraction']:.1f}% of {args.input} ({args.samples} sample(s)) "
          f"into {out} in {result.seconds:.1f} s")
    return 0
