"""Does the default model sample in-distribution scenes, without anomalies, without memorising?

Run:  python experiments/model_quality.py --root data/world [--model default] [--n 64] [--grid FILE.png]

1. Anomaly check: a per-pixel OOD classifier (gradient boosting on colour and local texture),
   trained on labelled world OOD scenes, flags pixels of the model's unguided samples, of held-out
   in-distribution scenes and of held-out OOD scenes. Samples should look like the ID scenes.
2. Memorisation check: distance of each sample to its nearest training image, against the same
   for held-out ID scenes (a memorising model gives samples much closer than held-out images).
3. A sample grid.
Prints a markdown summary; ``--json`` writes the figures.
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
from scipy import ndimage  # noqa: E402
from sklearn.ensemble import HistGradientBoostingClassifier  # noqa: E402
from sklearn.metrics import average_precision_score  # noqa: E402
from torchvision.utils import save_image as save_grid  # noqa: E402

from anomsynth.data.classes import ood_mask  # noqa: E402
from anomsynth.data.rugd import RUGDDataset  # noqa: E402
from anomsynth.diffusion.loaders import load_model  # noqa: E402
from anomsynth.diffusion.sampler import sample_unguided  # noqa: E402
from anomsynth.diffusion.train import find_images, load_training_images  # noqa: E402
from anomsynth.imageio import resize  # noqa: E402


def pixel_features(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) float [0, 1] -> (H*W, F): colour, local mean/std at two scales, gradient, row."""
    feats = [image]
    for size in (3, 9):
        mean = ndimage.uniform_filter(image, size=(size, size, 1))
        sq = ndimage.uniform_filter(image**2, size=(size, size, 1))
        feats += [mean, np.sqrt(np.clip(sq - mean**2, 0, None))]
    gray = image.mean(2)
    feats.append(np.hypot(ndimage.sobel(gray, 0), ndimage.sobel(gray, 1))[..., None])
    rows = np.broadcast_to(np.linspace(0, 1, image.shape[0])[:, None, None], (*image.shape[:2], 1))
    feats.append(rows)
    return np.concatenate(feats, axis=2).reshape(-1, sum(f.shape[2] for f in feats))


def to_hwc(image: torch.Tensor) -> np.ndarray:
    return image.permute(1, 2, 0).numpy().astype(np.float64)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", default="data/world")
    parser.add_argument("--model", default="default")
    parser.add_argument("--n", type=int, default=64, help="samples and held-out images")
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--grid", default=None, help="write the sample grid here")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    root = Path(args.root)
    denoiser = load_model(args.model)
    size = tuple(denoiser.image_size)

    started = time.perf_counter()
    samples = torch.cat([sample_unguided(denoiser, min(16, args.n - k), steps=args.steps, seed=1000 + k)
                         for k in range(0, args.n, 16)])
    sample_seconds = (time.perf_counter() - started) / args.n
    if args.grid:
        save_grid(samples[:64], args.grid, nrow=8, padding=2, pad_value=1.0)

    ood = RUGDDataset(root, ["world-ood"])
    id_test = RUGDDataset(root, ["world-test"])
    n_fit = min(len(ood) // 2, 100)
    x_fit, y_fit = [], []
    rng = np.random.default_rng(0)
    for k in range(n_fit):
        s = ood[k]
        image, mask = to_hwc(resize(s.image, size)), ood_mask(resize_label(s.label, size))
        f, y = pixel_features(image), mask.reshape(-1)
        pick = np.concatenate(
            [
                np.flatnonzero(y),
                rng.choice(np.flatnonzero(~y), size=min((~y).sum(), 4 * max(1, y.sum())), replace=False),
            ]
        )
        x_fit.append(f[pick]), y_fit.append(y[pick])
    classifier = HistGradientBoostingClassifier(max_iter=200, random_state=0).fit(
        np.concatenate(x_fit), np.concatenate(y_fit)
    )

    def flagged(images) -> float:
        return float(
            np.mean([(classifier.predict_proba(pixel_features(to_hwc(im)))[:, 1] > 0.5).mean() for im in images])
        )

    held_ood = [ood[k] for k in range(n_fit, min(len(ood), n_fit + args.n))]
    ood_images = [resize(s.image, size) for s in held_ood]
    ood_scores = np.concatenate([classifier.predict_proba(pixel_features(to_hwc(im)))[:, 1] for im in ood_images])
    ood_truth = np.concatenate([ood_mask(resize_label(s.label, size)).reshape(-1) for s in held_ood])
    id_images = [resize(id_test[k].image, size) for k in range(min(args.n, len(id_test)))]
    report = {
        "samples_flagged": flagged(samples),
        "id_test_flagged": flagged(id_images),
        "ood_test_flagged": flagged(ood_images),
        "ood_test_true_fraction": float(ood_truth.mean()),
        "classifier_ap_on_ood_test": float(average_precision_score(ood_truth, ood_scores)),
    }

    train = load_training_images(find_images(root), size, progress=False).float().div(255)
    small = lambda x: torch.nn.functional.avg_pool2d(x, 2).flatten(1)  # noqa: E731
    train_flat = small(train)
    def nn_distance(images: torch.Tensor) -> np.ndarray:
        return torch.cdist(small(images), train_flat).min(dim=1).values.numpy() / np.sqrt(train_flat.shape[1])
    d_samples, d_held = nn_distance(samples), nn_distance(torch.stack(id_images))
    report.update({
        "nn_rms_distance_samples_median": float(np.median(d_samples)),
        "nn_rms_distance_heldout_median": float(np.median(d_held)),
        "nn_rms_distance_samples_min": float(d_samples.min()),
        "training_images": int(train.shape[0]),
        "seconds_per_sample": sample_seconds,
    })
    print("| check | value |\n|---|---:|")
    for key, value in report.items():
        print(f"| {key} | {value:.4g} |")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))


def resize_label(label: np.ndarray, size) -> np.ndarray:
    """Nearest-neighbour resize of an (H, W) label map to ``size``."""
    t = torch.from_numpy(label)[None, None].float()
    return torch.nn.functional.interpolate(t, size=size, mode="nearest")[0, 0].long().numpy()


if __name__ == "__main__":
    main()
