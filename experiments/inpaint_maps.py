"""Anomaly maps from inpainting, against the default map: three ways to use the model's fills.

    OMP_NUM_THREADS=1 python experiments/inpaint_maps.py --root data/world --n 30 [--variants refine,leaveout,plausible]

For the first N ``world-ood`` scenes of ROOT (a validation split: the negative results in
docs/experiments/edit-quality.md
come from ``data/world`` and ``data/novel/novel-val``), with the built-in model:

* ``first``: the default detector's map (6 samples x 8 steps, fused analysis).
* ``refine``: a second pass that inpaints the top ``--fraction`` of the first map's pixels (grown
  by one model pixel; 3 fills) and scores input vs fill with the same analysis; reported alone
  and added to the first map, with the refined edit's error to the clean twin.
* ``leaveout``: every pixel inpainted from the rest: four interleaved groups of ``--tile``-pixel
  tiles (at the model's resolution), each group filled with the others kept; the composite (each
  pixel from the run that hid it) scored like an edit.
* ``plausible``: ``--fills`` such composites; a pixel's score is its CIELAB distance (blurred,
  sigma 1 px) to the fills' mean over their spread (+2 Delta-E), or to the nearest fill; segment mean.

Fills: ``anomsynth.diffusion.inpaint`` (10 DDIM steps, 4 resamples). AP is scikit-learn's average
precision of the OOD pixels, pooled over the images and averaged per image (unweighted: not the
eval harness's class-weighted figure). Prints a table and a JSON line.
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
from scipy.ndimage import gaussian_filter  # noqa: E402
from skimage.color import rgb2lab  # noqa: E402
from sklearn.metrics import average_precision_score  # noqa: E402

from anomsynth.analysis.analyzer_config import AnalyzerConfig  # noqa: E402
from anomsynth.analysis.segments import segment_mean  # noqa: E402
from anomsynth.data.classes import ood_mask  # noqa: E402
from anomsynth.data.rugd import RUGDDataset  # noqa: E402
from anomsynth.diffusion.inpaint import InpaintConfig, inpaint_images, inpaint_model_range  # noqa: E402
from anomsynth.imageio import from_model_range, load_image, resize, to_model_range  # noqa: E402
from anomsynth.pipeline import Detector, DetectorConfig  # noqa: E402

FILL = InpaintConfig(steps=10, resample=4)


def checkerboard_groups(size: tuple[int, int], tile: int) -> torch.Tensor:
    """(4, 1, h, w) masks: tiles of ``tile`` pixels in four interleaved groups covering the image once."""
    yy, xx = torch.meshgrid(torch.arange(size[0]), torch.arange(size[1]), indexing="ij")
    group = ((yy // tile) % 2) * 2 + ((xx // tile) % 2)
    return torch.stack([(group == k).float() for k in range(4)])[:, None]


def leave_out_composites(
    denoiser, image_model: torch.Tensor, groups: torch.Tensor, fills: int, seed: int
) -> torch.Tensor:
    """``fills`` composites (fills, 3, h, w) in [0, 1]: each pixel from the fill of the group that hid it."""
    n = groups.shape[0]
    x = to_model_range(image_model)[None].repeat(n * fills, 1, 1, 1)
    filled = inpaint_model_range(
        denoiser, x, groups.repeat(fills, 1, 1, 1), FILL, seeds=[seed + j for j in range(n * fills)]
    )
    return torch.stack([from_model_range((filled[k * n:(k + 1) * n] * groups).sum(0)) for k in range(fills)])


def blurred_lab(image: torch.Tensor) -> np.ndarray:
    """(3, h, w) in [0, 1] -> (h, w, 3) CIELAB, each channel Gaussian-blurred (sigma 1 px)."""
    lab = rgb2lab(image.permute(1, 2, 0).numpy())
    return np.stack([gaussian_filter(lab[..., c], 1.0) for c in range(3)], axis=-1)


def plausibility_scores(image: torch.Tensor, fills: torch.Tensor) -> dict[str, np.ndarray]:
    """Distance of the input to its fills (h, w): to their mean over their spread, and to the nearest."""
    x, many = blurred_lab(image), np.stack([blurred_lab(f) for f in fills])
    mean = many.mean(0)
    spread = np.linalg.norm(many - mean, axis=-1).mean(0)
    return {"spread": np.linalg.norm(x - mean, axis=-1) / (spread + 2.0),
            "nearest": np.linalg.norm(many - x, axis=-1).min(0)}


def aps(maps: list[np.ndarray], truths: list[np.ndarray]) -> tuple[float, float]:
    """(pooled AP, mean per-image AP) of the OOD pixels."""
    pooled = average_precision_score(
        np.concatenate([t.ravel() for t in truths]), np.concatenate([m.ravel() for m in maps])
    )
    return float(pooled), float(np.mean([average_precision_score(t.ravel(), m.ravel()) for m, t in zip(maps, truths)]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", default="data/world")
    parser.add_argument("--n", type=int, default=30)
    parser.add_argument("--variants", default="refine,leaveout,plausible")
    parser.add_argument("--fraction", type=float, default=0.2, help="refine: share of the pixels inpainted")
    parser.add_argument("--tile", type=int, default=12, help="leaveout / plausible: tile size (model pixels)")
    parser.add_argument("--fills", type=int, default=4, help="plausible: composites per image")
    args = parser.parse_args()
    torch.set_num_threads(1)
    variants = args.variants.split(",")
    root = Path(args.root)
    detector = Detector(DetectorConfig(analysis=AnalyzerConfig(embedding="none")))
    denoiser, analyzer = detector.denoiser, detector.analyzer
    size = denoiser.image_size
    groups = checkerboard_groups(size, args.tile)
    dataset = RUGDDataset(root, ["world-ood"])
    maps: dict[str, list[np.ndarray]] = {}
    truths, edit_errors, started = [], {"first": [], "refine": []}, time.perf_counter()
    for k in range(min(args.n, len(dataset))):
        sample = dataset[k]
        truth = ood_mask(sample.label)
        if not truth.any():
            continue
        truths.append(truth)
        image = sample.image.float()
        small = resize(image, size)
        twin = resize(load_image(root / "RUGD_clean-twins" / "world-ood" / f"{sample.name}.png"), size)
        inside = F.interpolate(torch.from_numpy(truth)[None, None].float(), size=size, mode="nearest")[0, 0] > 0
        base = (small - twin).abs().mean(0)[inside].mean()

        def error(edit):  # (inside, the input's inside, outside) errors to the twin at the model's size
            to_twin = (edit - twin).abs().mean(0)
            return float(to_twin[inside].mean()), float(base), float(to_twin[~inside].mean())

        detection = detector.detect(image, seed=k)
        first = detection.anomaly
        maps.setdefault("first", []).append(first)
        edit_errors["first"].append(error(detection.edited_model))
        segments = detection.analysis.segment_ids
        if "refine" in variants:
            hot = first >= np.quantile(first, 1.0 - args.fraction)
            fills = inpaint_images(denoiser, [image] * 3, [torch.from_numpy(hot)] * 3, FILL,
                                   seeds=[100 * k + j for j in range(3)]).inpainted_model
            refined = analyzer.analyze_edits(detection.prepared, fills).anomaly  # the input prepared once
            maps.setdefault("refine", []).append(refined)
            maps.setdefault("first + refine", []).append(first + refined)
            edit_errors["refine"].append(error(fills[0]))
        if "leaveout" in variants or "plausible" in variants:
            composites = leave_out_composites(
                denoiser, small, groups, args.fills if "plausible" in variants else 1, 1000 * k
            )
        if "leaveout" in variants:
            shown_only = analyzer.prepare(image, size, segment_levels=segments)  # the shown level's segments
            left_out = analyzer.analyze_edits(shown_only, composites[:1], embedding="none").anomaly
            maps.setdefault("leaveout", []).append(left_out)
            maps.setdefault("first + leaveout", []).append(first + left_out)
        if "plausible" in variants:
            for name, score in plausibility_scores(small, composites).items():
                score = F.interpolate(torch.from_numpy(score)[None, None].float(), size=first.shape, mode="bilinear",
                                      align_corners=False)[0, 0].numpy()
                maps.setdefault(f"plausible ({name})", []).append(segment_mean(score, segments).astype(np.float32))
        print(f"{len(truths)} scenes, {time.perf_counter() - started:.0f} s", flush=True)
    figures = {name: aps(values, truths) for name, values in maps.items()}
    print(f"\n{len(truths)} OOD scenes of {root}; pixel AP (OOD pixels), pooled / mean per image\n")
    print("| map | pooled AP | per-image AP |\n|---|---:|---:|")
    for name, (pooled, per_image) in figures.items():
        print(f"| {name} | {pooled:.3f} | {per_image:.3f} |")
    quality = {}  # as experiments/edit_quality.py: the mean inside error over the input's mean inside error
    for name, values in edit_errors.items():
        if values:
            inside, base, outside = np.mean(values, axis=0)
            quality[name] = {"inside": inside, "input_inside": base, "ratio": inside / base, "outside": outside}
            print(f"edit ({name}): error to the twin inside {inside:.3f} = {inside / base:.2f} x the input's, "
                  f"outside {outside:.4f}")
    print(json.dumps({"n": len(truths), "ap": figures, "edit_error": quality, "args": vars(args)}))


if __name__ == "__main__":
    main()
