"""Validation loss of diffusion models on held-out in-distribution scenes (for the recipe table).

    OMP_NUM_THREADS=1 python experiments/validation_loss.py --root data/world --models default,OTHER [--n 64]

The same images, noise levels and noise for every model: the first N frames of ``world-val``
(never trained on), t = 50, 150, ..., 950, one fixed noise draw per (image, t). Reports the mean
squared error of mu0(x_t) against the clean image in [-1, 1] (the x0 error: what an edit's
quality rests on; comparable across prediction types) per t band and overall. Prints a markdown
table and a JSON line.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from anomsynth.data.rugd import RUGDDataset  # noqa: E402
from anomsynth.diffusion.loaders import load_model  # noqa: E402
from anomsynth.diffusion.noise_schedule import alpha_bar_at, q_sample  # noqa: E402
from anomsynth.imageio import resize, to_model_range  # noqa: E402

TIMESTEPS = tuple(range(50, 1000, 100))


def x0_errors(denoiser, images: torch.Tensor, seed: int = 0, batch: int = 16) -> dict[int, float]:
    """{t: mean squared error of mu0(x_t) to x0} over ``images`` (N, 3, h, w) in [-1, 1]."""
    generator = torch.Generator().manual_seed(seed)
    noise = {t: torch.randn(images.shape, generator=generator) for t in TIMESTEPS}
    out = {}
    with torch.inference_mode():
        for t in TIMESTEPS:
            index = t - 1
            errors = []
            for start in range(0, len(images), batch):
                x0 = images[start:start + batch]
                x_t = q_sample(x0, noise[t][start:start + batch], alpha_bar_at(denoiser.schedule, index))
                prediction = denoiser.predict(x_t, index).x0.clamp(-1, 1)
                errors.append(((prediction - x0) ** 2).flatten(1).mean(1))
            out[t] = float(torch.cat(errors).mean())
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", default="data/world")
    parser.add_argument("--models", default="default")
    parser.add_argument("--n", type=int, default=64)
    args = parser.parse_args()
    torch.set_num_threads(1)
    dataset = RUGDDataset(Path(args.root), ["world-val"])
    if len(dataset) == 0:
        raise SystemExit(f"no world-val frames under {args.root}")
    raw = [dataset[k].image for k in range(min(args.n, len(dataset)))]
    results = {}
    for name in args.models.split(","):
        denoiser = load_model(name)
        images = to_model_range(torch.stack([resize(image, denoiser.image_size) for image in raw]))
        results[name] = x0_errors(denoiser, images)
    print(f"{len(raw)} world-val scenes; MSE of mu0(x_t) to x0 in [-1, 1]\n")
    print("| model | t ≤ 350 | 350 < t ≤ 650 | t > 650 | all t |")
    print("|---|---:|---:|---:|---:|")
    for name, by_t in results.items():
        bands = [[v for t, v in by_t.items() if lo < t <= hi] for lo, hi in ((0, 350), (350, 650), (650, 1000))]
        cells = [sum(b) / len(b) for b in bands] + [sum(by_t.values()) / len(by_t)]
        print(f"| `{name}` | " + " | ".join(f"{c:.4f}" for c in cells) + " |")
    print(json.dumps({"n": len(raw), "timesteps": TIMESTEPS, "x0_mse": results}))


if __name__ == "__main__":
    main()
