"""How well do edits remove anomalies? Error to the clean twin inside and outside the anomaly masks.

Run:  python experiments/edit_quality.py --root data/world [--n 50] [--model default]
          [--modes reverse,reverse-approx,forward,mismatched,none] [--strengths 3e3,1e4,3e4]
          [--steps 50] [--t-start 600 | --t-starts 600,800] [--robust-scales none,0.2]
          [--evaluate-at x_t] [--resample 4]

For each OOD scene of the world (``world-ood``) the clean twin is the ideal edit. A good edit
changes a lot inside the anomaly mask (error to the twin small there, and far from the input) and
little outside (error to the twin small, i.e. the scene is kept). Errors are mean absolute
differences in [0, 1] at the model's resolution. Prints a markdown table and writes JSON.

Mode ``inpaint-oracle`` is no edit a user can run on an unlabelled image: the model inpaints each
scene's true anomaly mask (grown by one model pixel; ``anomsynth/diffusion/inpaint.py``, DDIM
``--steps`` from pure noise, RePaint resampling ``--resample``), i.e. fills the anomaly without
being shown it. It measures how well the model *could* remove an anomaly when it knows where.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from anomsynth.data.classes import ood_mask  # noqa: E402
from anomsynth.data.rugd import RUGDDataset  # noqa: E402
from anomsynth.diffusion.edit import edit_images  # noqa: E402
from anomsynth.diffusion.edit_config import EditConfig, optional_float, optional_int  # noqa: E402
from anomsynth.diffusion.inpaint import InpaintConfig, inpaint_images  # noqa: E402
from anomsynth.diffusion.loaders import load_model  # noqa: E402
from anomsynth.imageio import load_image, resize  # noqa: E402

ORACLE = "inpaint-oracle"  # the model fills each scene's true anomaly mask (see the docstring)
UNGUIDED = ("none", ORACLE)


def load_ood_scenes(root: Path, n: int):
    """(inputs, twins, masks) at full size: lists of (3,H,W), (3,H,W), (H,W) bool."""
    dataset = RUGDDataset(root, ["world-ood"])
    inputs, twins, masks = [], [], []
    for k in range(min(n, len(dataset))):
        sample = dataset[k]
        inputs.append(sample.image)
        twins.append(load_image(root / "RUGD_clean-twins" / "world-ood" / f"{sample.name}.png"))
        masks.append(ood_mask(sample.label))
    return inputs, twins, masks


def region_errors(edited: torch.Tensor, twin: torch.Tensor, source: torch.Tensor, mask: np.ndarray) -> dict:
    """Mean |edited - twin| and |edited - input| inside / outside the mask ((3,h,w) tensors)."""
    m = torch.from_numpy(mask)
    to_twin = (edited - twin).abs().mean(0)
    to_input = (edited - source).abs().mean(0)
    return {"twin_in": float(to_twin[m].mean()), "twin_out": float(to_twin[~m].mean()),
            "input_in": float(to_input[m].mean()), "input_out": float(to_input[~m].mean())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", default="data/world")
    parser.add_argument("--model", default="default")
    parser.add_argument("--n", type=int, default=50)
    parser.add_argument("--modes", default="reverse,reverse-approx,forward,mismatched,none")
    parser.add_argument("--strengths", default="3e3,1e4,3e4")
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--t-start", default=None, help="start t (None: pure noise)")
    parser.add_argument("--t-starts", default=None, help="several starts, comma-separated ('none': pure noise)")
    parser.add_argument(
        "--robust-scales", default="none", help="robust similarity scales, comma-separated ('none': squared)"
    )
    parser.add_argument("--evaluate-at", default=EditConfig.evaluate_at, help="x_t (DDIM allows only x_t)")
    parser.add_argument(
        "--resample", type=int, default=InpaintConfig.resample, help="RePaint resampling (inpaint-oracle)"
    )
    parser.add_argument("--batch", type=int, default=25)
    parser.add_argument("--json", default=None, help="write all figures here")
    args = parser.parse_args()
    denoiser = load_model(args.model)
    size = denoiser.image_size
    inputs, twins, masks = load_ood_scenes(Path(args.root), args.n)
    small_inputs = [resize(x, size) for x in inputs]
    small_twins = [resize(x, size) for x in twins]
    small_masks = [
        F.interpolate(torch.from_numpy(m)[None, None].float(), size=size, mode="nearest")[0, 0].bool().numpy()
        for m in masks
    ]
    keep = [k for k, m in enumerate(small_masks) if m.any()]
    baseline = np.mean(
        [region_errors(small_inputs[k], small_twins[k], small_inputs[k], small_masks[k])["twin_in"] for k in keep]
    )
    starts = [optional_int(t) for t in (args.t_starts or str(args.t_start)).split(",")]
    scales = [optional_float(c) for c in args.robust_scales.split(",")]
    settings = [(mode, strength, t_start, scale)
                for mode in args.modes.split(",")
                for strength in ([0.0] if mode in UNGUIDED else [float(s) for s in args.strengths.split(",")])
                for t_start in ([None] if mode == ORACLE else starts)
                for scale in (scales if mode not in UNGUIDED else [None])]
    rows = []
    for mode, strength, t_start, scale in settings:
        started = time.perf_counter()
        edited = []
        for start in range(0, len(keep), args.batch):
            chunk = keep[start:start + args.batch]
            if mode == ORACLE:
                config = InpaintConfig(steps=args.steps, resample=args.resample, seed=start)
                edited += list(
                    inpaint_images(
                        denoiser,
                        [small_inputs[k] for k in chunk],
                        [torch.from_numpy(small_masks[k]) for k in chunk],
                        config,
                    ).inpainted_model
                )
                continue
            config = EditConfig(guidance=mode, strength=strength, steps=args.steps, t_start=t_start,
                                evaluate_at=args.evaluate_at, seed=0, robust_scale=scale)
            with torch.no_grad():
                edited += list(edit_images(denoiser, [small_inputs[k] for k in chunk], config).edited_model)
        seconds = time.perf_counter() - started
        errors = [region_errors(e, small_twins[k], small_inputs[k], small_masks[k]) for e, k in zip(edited, keep)]
        row = {"mode": mode, "strength": strength, "t_start": t_start, "robust_scale": scale,
               "seconds_per_image": seconds / len(keep),
               **{key: float(np.mean([e[key] for e in errors])) for key in errors[0]}}
        rows.append(row)
        print(
            f"{mode:>15} {strength:8.0e} t {t_start} c {scale}: "
            f"to twin in {row['twin_in']:.3f} out {row['twin_out']:.3f} | "
            f"to input in {row['input_in']:.3f} out {row['input_out']:.3f} ({row['seconds_per_image']:.2f} s/img)",
            flush=True,
        )
    print(f"\n{len(keep)} OOD scenes; input vs twin inside the masks (nothing removed): {baseline:.3f}; "
          f"steps {args.steps}, evaluated at {args.evaluate_at}\n")
    print(
        "| guidance | strength | start | robust scale | err. to twin, inside | ratio to input's "
        "| err. to twin, outside "
        "| change inside | change outside |"
    )
    print("|---|---:|---|---|---:|---:|---:|---:|---:|")
    for r in rows:
        start = "noise" if r["t_start"] is None else r["t_start"]
        scale = "–" if r["robust_scale"] is None else f"{r['robust_scale']:g}"
        print(
            f"| {r['mode']} | {r['strength']:.0e} | {start} | {scale} | {r['twin_in']:.3f} | "
            f"{r['twin_in'] / baseline:.2f} | "
            f"{r['twin_out']:.3f} | {r['input_in']:.3f} | {r['input_out']:.3f} |"
        )
    if args.json:
        Path(args.json).write_text(
            json.dumps({"rows": rows, "input_vs_twin_inside": baseline, "args": vars(args)}, indent=1)
        )


if __name__ == "__main__":
    main()
