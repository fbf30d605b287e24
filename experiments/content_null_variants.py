"""What should the expected in-distribution change depend on, and how to predict it? (validation)

    python experiments/content_null_variants.py --world data/world --runs runs/val-world-v3 runs/val-novel-v3

1. Null pairs: ``--n-null`` evenly spaced ``world-val`` scenes (in-distribution) of ``--world``, each
   detected with the defaults (seed 1000 + k); their inputs and per-space raw maps are cached as
   ``NULL_DIR/<name>.npz``.
2. Each variant predicts a space's raw score from descriptor columns of the input
   (:func:`anomsynth.analysis.content_null.content_descriptor`; ``position`` = columns 6-7,
   ``pixel`` = colour + texture + position = 0-7, ``context`` = all 15) with a regressor
   (gradient-boosted quantile trees, a small MLP, or the mean of the k nearest null pixels), and the
   calibrated map is ``(raw - predicted) / scale`` (the shipped calibration's scales).
3. Each ``--runs`` folder is an ``eval`` output whose cache holds the edits of its images (e.g. the
   validation runs of the default); the variants are scored on them: pooled AP over pixels
   (unweighted), segment mean over the default superpixels, and the paired per-image AP difference
   against the global median [95% bootstrap].

Prints one markdown table. Choose on validation folders only.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from sklearn.ensemble import HistGradientBoostingRegressor  # noqa: E402
from sklearn.metrics import average_precision_score  # noqa: E402
from sklearn.neighbors import KNeighborsRegressor  # noqa: E402

from anomsynth.analysis.analyze import Analyzer  # noqa: E402
from anomsynth.analysis.analyzer_config import AnalyzerConfig  # noqa: E402
from anomsynth.analysis.content_null import content_descriptor  # noqa: E402
from anomsynth.analysis.fusion import CALIBRATION_FILE, Calibration, calibrate, fuse  # noqa: E402
from anomsynth.analysis.segments import segment_mean  # noqa: E402
from anomsynth.data.world import VAL_SCENE  # noqa: E402
from anomsynth.diffusion.loaders import DEFAULT_MODEL_DIR  # noqa: E402
from anomsynth.eval.datasets import Item, Source  # noqa: E402
from anomsynth.imageio import load_image  # noqa: E402

SPACES = ("lab", "texture")
COLUMNS = {"position": slice(6, 8), "pixel": slice(0, 8), "context": slice(0, 15)}


def null_pairs(world: Path, n: int, folder: Path) -> list[dict]:
    """Inputs and raw maps of ``n`` in-distribution scenes and their default edits (cached)."""
    from anomsynth.pipeline import Detector

    files = sorted((world / "RUGD_frames-with-annotations" / VAL_SCENE).glob("*.png"))
    chosen = [files[i] for i in np.round(np.linspace(0, len(files) - 1, n)).astype(int)]
    folder.mkdir(parents=True, exist_ok=True)
    detector, pairs = Detector(), []
    for k, path in enumerate(chosen):
        cached = folder / f"{path.stem}.npz"
        if not cached.is_file():
            image = load_image(path)
            scores = detector.detect(image, seed=1000 + k).analysis.space_scores
            np.savez(cached, image=image.numpy(), **scores)
        with np.load(cached) as data:
            pairs.append({key: data[key] for key in data.files})
    return pairs


def fit_mlp(x: np.ndarray, y: np.ndarray, steps: int = 3000, seed: int = 0):
    """A 2-hidden-layer MLP regressing ``y (N, S)`` on ``x (N, F)`` with the L1 loss (the median)."""
    torch.manual_seed(seed)
    x, y = torch.from_numpy(x).float(), torch.from_numpy(y).float()
    mean, std = x.mean(0), x.std(0).clamp_min(1e-6)
    net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], 64), torch.nn.SiLU(), torch.nn.Linear(64, 64),
                              torch.nn.SiLU(), torch.nn.Linear(64, y.shape[1]))
    optimiser = torch.optim.Adam(net.parameters(), 3e-3)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, steps)
    generator = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        batch = torch.randint(0, len(x), (4096,), generator=generator)
        loss = (net((x[batch] - mean) / std) - y[batch]).abs().mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
    return lambda q: net((torch.from_numpy(q).float() - mean) / std).detach().numpy()


def fit_variants(pairs: list[dict], pixels: int, knn_pixels: int, seed: int = 0) -> dict:
    """Variant name -> predictor ``(h*w, 15) descriptors -> (h*w, S)`` expected raw scores."""
    x = np.concatenate([content_descriptor(torch.from_numpy(p["image"])) for p in pairs])
    y = np.stack([np.concatenate([p[s].ravel() for p in pairs]) for s in SPACES], 1)
    keep = np.random.default_rng(seed).permutation(len(x))[:pixels]
    x, y = x[keep], y[keep]

    def trees(columns):
        models = [HistGradientBoostingRegressor(loss="quantile", quantile=0.5, max_iter=200, random_state=seed)
                  .fit(x[:, columns], y[:, j]) for j in range(len(SPACES))]
        return lambda q: np.stack([m.predict(q[:, columns]) for m in models], 1)

    def neighbours(k):  # on the first knn_pixels of the kept pixels (the shipped content null keeps 30,000)
        xk, yk = x[:knn_pixels], y[:knn_pixels]
        mean, std = xk.mean(0), xk.std(0) + 1e-6
        model = KNeighborsRegressor(k).fit((xk - mean) / std, yk)
        return lambda q: model.predict((q - mean) / std)

    variants = {f"trees, {name}": trees(columns) for name, columns in COLUMNS.items()}
    variants["MLP, context"] = fit_mlp(x, y)
    variants.update({f"{k} nearest, context": neighbours(k) for k in (16, 32, 64)})
    return variants


def score_run(run: Path, calibration: Calibration, variants: dict) -> dict:
    """Per variant: (pooled AP, per-image APs) on an eval run's cached edits (mean of its samples)."""
    info = json.loads((run / "run.json").read_text())
    source = Source(info["dataset"], info["root"], info.get("subset", "ood"))
    edits = next((run / "cache" / "edits").iterdir())
    items = [Item(**d) for d in json.loads((run / "items.json").read_text())]
    items = [item for item in items if (edits / f"{item.name}.npy").is_file()]
    analyzer = Analyzer(AnalyzerConfig(embedding="none"))
    maps, truth = {}, []
    for item in items:
        image, label = source.load(item)
        samples = torch.from_numpy(np.load(edits / f"{item.name}.npy"))
        result = analyzer.analyze_edits(analyzer.prepare(image, tuple(samples.shape[-2:])), samples)
        ids = result.segment_ids
        raw = result.space_scores  # the mean over the samples (the default sample rule)
        h, w = image.shape[-2:]
        descriptors = content_descriptor(image)
        calibrated = {"global median": fuse([calibrate(raw[s], calibration.stats(s)) for s in SPACES])}
        for name, predict in variants.items():
            expected = predict(descriptors).reshape(h, w, len(SPACES))
            calibrated[name] = fuse(
                [calibrate(raw[s], calibration.stats(s), expected[..., j]) for j, s in enumerate(SPACES)]
            )
        for name, m in calibrated.items():
            maps.setdefault(name, []).append(segment_mean(m, ids))
        ood, void = source.masks(label)
        truth.append((ood, ~void))
    out = {}
    for name, ms in maps.items():
        y = np.concatenate([o[v] for o, v in truth])
        s = np.concatenate([m[v] for m, (o, v) in zip(ms, truth)])
        per_image = np.array([average_precision_score(o[v], m[v]) for m, (o, v) in zip(ms, truth)])
        out[name] = (average_precision_score(y, s), per_image)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world", type=Path, default=Path("data/world"), help="world dataset with world-val")
    parser.add_argument("--runs", type=Path, nargs="+", required=True, help="eval output folders (validation)")
    parser.add_argument("--n-null", type=int, default=80)
    parser.add_argument("--null-dir", type=Path, default=Path("runs/content-null-pairs"))
    parser.add_argument("--pixels", type=int, default=120000, help="null pixels the trees and the MLP are fitted on")
    parser.add_argument("--knn-pixels", type=int, default=30000, help="null pixels the nearest-neighbour means keep")
    args = parser.parse_args()
    torch.set_num_threads(1)
    calibration = Calibration.load(DEFAULT_MODEL_DIR / CALIBRATION_FILE)
    variants = fit_variants(null_pairs(args.world, args.n_null, args.null_dir), args.pixels, args.knn_pixels)
    results = {run: score_run(run, calibration, variants) for run in args.runs}
    rng = np.random.default_rng(0)
    print("| expected change from | " + " | ".join(f"{run.name}: AP | paired ΔAP [95%]" for run in args.runs) + " |")
    print("|---|" + "---:|---|" * len(args.runs))
    for name in ["global median", *variants]:
        cells = []
        for run in args.runs:
            pooled, per_image = results[run][name]
            d = per_image - results[run]["global median"][1]
            boot = [rng.choice(d, len(d)).mean() for _ in range(1000)]
            cells.append(
                f"{pooled:.3f} | {d.mean():+.3f} [{np.percentile(boot, 2.5):+.3f}, {np.percentile(boot, 97.5):+.3f}]"
            )
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
