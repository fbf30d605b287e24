"""Calibrate the built-in model's domain check (anomsynth/domain.py) and measure its rates.

World scenes come from ``python -m anomsynth world`` folders (RUGD layout); real photos from the
images scikit-image ships (``skimage.data``, nothing downloaded) and scikit-learn's two sample
photos. Each photo gives its full frame plus ``--crops`` random crops (H:W = 0.8, like RUGD's
frames); photos are split by name into a calibration half and a held-out half, so no crop of a
held-out photo is ever seen.

Fit: mean and shrunk covariance of the descriptor vector on the first half of the world's
validation scenes; threshold: the ``--quantile`` of the scores of the other half. Reported:
false-alarm rate on in-distribution world scenes (calibration: the validation scenes; held-out:
ID test frames of the given roots) and on OOD world scenes (anomalies inside the world: should
mostly pass), hit rate on the calibration and held-out photos.

    python -m anomsynth world data/domain-w0 --n-train 1 --n-val 400 --n-test 200 --seed 0
    python -m anomsynth world data/domain-w1 --n-train 1 --n-val 20 --n-test 300 --seed 1
    python experiments/domain_calibration.py --val data/domain-w0 --test data/domain-w0,data/domain-w1 \\
        --out assets/default-model/domain.json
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

from anomsynth import domain  # noqa: E402
from anomsynth.diffusion.loaders import load_model  # noqa: E402
from anomsynth.imageio import load_image  # noqa: E402

SKIMAGE_PHOTOS = ("astronaut", "brick", "camera", "cell", "chelsea", "clock", "coffee", "coins", "grass", "gravel",
                  "hubble_deep_field", "immunohistochemistry", "microaneurysms", "moon", "motorcycle_left",
                  "motorcycle_right", "page", "retina", "rocket", "text")
SKLEARN_PHOTOS = ("china", "flower")


def as_tensor(array: np.ndarray) -> torch.Tensor:
    """(H, W) or (H, W, 3|4) array of any dtype -> (3, H, W) float in [0, 1]."""
    from skimage import img_as_float

    x = img_as_float(array)
    if x.ndim == 2:
        x = np.repeat(x[..., None], 3, axis=2)
    return torch.from_numpy(np.ascontiguousarray(x[..., :3], dtype=np.float32)).permute(2, 0, 1).clamp(0, 1)


def photos() -> dict[str, torch.Tensor]:
    """The shipped photos by name, each (3, H, W) in [0, 1]."""
    import skimage.data as data
    from sklearn.datasets import load_sample_images

    found = {}
    for name in SKIMAGE_PHOTOS:
        if name.startswith("motorcycle"):
            left, right, _ = data.stereo_motorcycle()
            found[name] = as_tensor(left if name.endswith("left") else right)
        else:
            found[name] = as_tensor(getattr(data, name)())
    for name, image in zip(SKLEARN_PHOTOS, load_sample_images().images):
        found[name] = as_tensor(image)
    return found


def crops(image: torch.Tensor, n: int, rng: np.random.Generator, aspect: float = 0.8) -> list[torch.Tensor]:
    """The full frame and ``n`` random crops of H:W = ``aspect`` covering 40-90 % of the short side."""
    out = [image]
    _, h, w = image.shape
    for _ in range(n):
        ch = int(min(h, w * aspect) * rng.uniform(0.4, 0.9))
        cw = int(ch / aspect)
        y, x = rng.integers(0, h - ch + 1), rng.integers(0, w - cw + 1)
        out.append(image[:, y:y + ch, x:x + cw])
    return out


def world_frames(root: str, split: str) -> list[Path]:
    return sorted((Path(root) / "RUGD_frames-with-annotations" / split).glob("*.png"))


def vectors(images, denoiser) -> np.ndarray:
    return np.stack([domain.descriptor(image if isinstance(image, torch.Tensor) else load_image(image), denoiser)
                     for image in images])


def rate(scores: np.ndarray, threshold: float) -> dict:
    flagged = int((scores > threshold).sum())
    return {"flagged": flagged, "n": len(scores), "rate": round(flagged / max(1, len(scores)), 4)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="default")
    parser.add_argument("--val", required=True, help="world root whose world-val scenes calibrate")
    parser.add_argument("--test", default="", help="held-out world roots, comma-separated")
    parser.add_argument("--crops", type=int, default=4, help="random crops per photo besides the full frame")
    parser.add_argument("--quantile", type=float, default=0.98, help="threshold: this quantile of held-back val scores")
    parser.add_argument("--shrinkage", type=float, default=0.2, help="covariance shrunk toward its diagonal")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="write the calibration here (domain.json)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    started = time.perf_counter()
    denoiser = load_model(args.model)
    val = world_frames(args.val, "world-val")
    fit_files, thr_files = val[: len(val) // 2], val[len(val) // 2:]
    timed = time.perf_counter()
    v_fit, v_thr = vectors(fit_files, denoiser), vectors(thr_files, denoiser)
    per_check = (time.perf_counter() - timed) / len(val)
    mean, precision = domain.fit_gaussian(v_fit, args.shrinkage)
    s_fit, s_thr = domain.mahalanobis2(v_fit, mean, precision), domain.mahalanobis2(v_thr, mean, precision)
    threshold = float(np.quantile(s_thr, args.quantile))

    rng = np.random.default_rng(args.seed)
    named = photos()
    names = sorted(named)
    calib_names, held_names = names[0::2], names[1::2]
    photo_scores = {n: domain.mahalanobis2(vectors(crops(named[n], args.crops, rng), denoiser), mean, precision)
                    for n in names}
    results = {"threshold": threshold, "world_val_fit": rate(s_fit, threshold),
               "world_val_threshold_half": rate(s_thr, threshold)}
    for group, members in (("photos_calibration", calib_names), ("photos_held_out", held_names)):
        scores = np.concatenate([photo_scores[n] for n in members])
        results[group] = {**rate(scores, threshold), "photos": members,
                          "missed": {n: int((photo_scores[n] <= threshold).sum()) for n in members
                                     if (photo_scores[n] <= threshold).any()}}
    for root in [r for r in args.test.split(",") if r]:
        for split in ("world-test", "world-ood"):
            scores = domain.mahalanobis2(vectors(world_frames(root, split), denoiser), mean, precision)
            results[f"{Path(root).name}/{split}"] = {**rate(scores, threshold),
                                                     "median_score": round(float(np.median(scores)), 2)}
    results["photo_median_score"] = round(float(np.median(np.concatenate(list(photo_scores.values())))), 2)
    results["world_val_median_score"] = round(float(np.median(s_thr)), 2)
    results["seconds"] = round(time.perf_counter() - started, 1)
    results["seconds_per_check_incl_png_read"] = round(per_check, 3)
    results["threads"] = args.threads
    print(json.dumps(results, indent=1))
    if args.out:
        info = {"made_by": "python experiments/domain_calibration.py " + " ".join(
            f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if v not in (None, "") and k != "out"),
            "fit": f"{len(fit_files)} world-val scenes ({Path(args.val).name}, first half)",
            "threshold": f"{args.quantile} quantile of {len(thr_files)} other world-val scenes",
            "shrinkage": args.shrinkage, "rates": results}
        calibration = domain.DomainCalibration(tuple(domain.DEFAULT_TIMESTEPS), mean, precision, threshold,
                                               model=args.model, features=domain.feature_names(),
                                               image_size=denoiser.image_size, info=info)
        print("wrote", calibration.save(args.out))


if __name__ == "__main__":
    main()
