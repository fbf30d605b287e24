"""What the edit costs: the default analysis given the model's edits, and given a perfect edit.

    python experiments/analysis_ceiling.py --run runs/val-world-final --root data/world
    python experiments/analysis_ceiling.py --run runs/val-novel-final --root data/novel/novel-val

``--run`` is an ``eval`` output folder (its ``items.json``, ``cache/labels`` and the cached map of
``--method``, the model's edits analysed as ``eval`` did); ``--root`` the world dataset it was run
on, which holds each OOD frame's *clean twin* (the same scene without its anomalies). For every
frame with a cached map, the default analysis (the built-in model's calibration) is run once more
with the twin as the edit: a perfect edit, which changes the anomalies and nothing else. Printed:
the mean per-image AP (unweighted, pixels of the frame) of both, and their paired difference with
a 95% bootstrap interval over frames. The gap is what the edit loses; 1 − the twin's AP is what the
analysis loses even with a perfect edit. (Per-image AP, not Table I's class-weighted pooled AP.)
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from sklearn.metrics import average_precision_score  # noqa: E402

from anomsynth.analysis.analyze import Analyzer  # noqa: E402
from anomsynth.analysis.analyzer_config import AnalyzerConfig  # noqa: E402
from anomsynth.data.classes import ood_mask  # noqa: E402
from anomsynth.data.world import WorldDataset  # noqa: E402
from anomsynth.imageio import load_image  # noqa: E402
from anomsynth.pipeline import resolve_analysis  # noqa: E402


def mean_interval(values: np.ndarray, resamples: int = 2000, seed: int = 0) -> tuple[float, float]:
    """The 95% bootstrap interval of the mean of ``values (N,)`` over resampled frames."""
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, len(values), (resamples, len(values)))].mean(1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", required=True, help="eval output folder with cached maps")
    parser.add_argument("--root", required=True, help="the world dataset the run evaluated (with clean twins)")
    parser.add_argument(
        "--method", default="ours", help="method whose cached maps are the model's edits' (default ours)"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    run, world = Path(args.run), WorldDataset(args.root)
    analyzer = Analyzer(resolve_analysis(AnalyzerConfig(embedding="none"), "default", "cpu"))
    edit_ap, twin_ap = [], []
    for item in json.loads((run / "items.json").read_text()):
        cached = run / "cache" / "maps" / args.method / f"{item['name']}.npz"
        if not cached.is_file() or not world.has_twin(item["name"]):
            continue
        truth = ood_mask(np.load(run / "cache" / "labels" / f"{item['name']}.npy")).ravel()
        if not truth.any():
            continue
        twin = world.clean_twin(item["name"]).image
        perfect = analyzer(load_image(item["image"]), twin).anomaly
        edit_ap.append(average_precision_score(truth, np.load(cached)["anomaly"].ravel()))
        twin_ap.append(average_precision_score(truth, perfect.ravel()))
    if not edit_ap:
        raise SystemExit(f"no cached {args.method} maps with clean twins in {run}")
    edit_ap, twin_ap = np.array(edit_ap), np.array(twin_ap)
    print(f"{len(edit_ap)} frames of {run} ({args.root}), per-image AP, the default analysis:")
    print("| edit | AP [95%] |\n|---|---|")
    print(
        "| the model's (cached `{}` maps) | {:.3f} [{:.3f}, {:.3f}] |".format(
            args.method, edit_ap.mean(), *mean_interval(edit_ap)
        )
    )
    print(
        "| the clean twin (a perfect edit) | {:.3f} [{:.3f}, {:.3f}] |".format(twin_ap.mean(), *mean_interval(twin_ap))
    )
    gap = twin_ap - edit_ap
    print("| paired gap, twin − model | {:+.3f} [{:+.3f}, {:+.3f}] |".format(gap.mean(), *mean_interval(gap)))


if __name__ == "__main__":
    main()
