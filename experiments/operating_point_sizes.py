"""Does the built-in model's operating point hold on held-out in-distribution scenes, and at
another input size?

    OMP_NUM_THREADS=1 python experiments/operating_point_sizes.py [--n 8] [--sizes 64x80,256x320]

Renders N world scenes without anomalies (seeds 900000 ..., none of them a ``world-val`` scene
the point was measured on), runs the default ``detect`` on each at every size, and prints the
share of their pixels above the calibration's 1 % and 5 % thresholds (the ID false-positive
rates those thresholds stand for), per size.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from anomsynth.pipeline import Detector  # noqa: E402
from anomsynth.world import render_scene  # noqa: E402

FIRST_SEED = 900_000


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=8, help="scenes per size")
    parser.add_argument("--sizes", default="64x80,256x320", help="comma-separated HxW")
    args = parser.parse_args()
    detector = Detector()
    point = detector.operating_point
    thresholds = {fpr: point.threshold_at(fpr) for fpr in (0.01, 0.05)}
    for size in [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]:
        started, above = time.perf_counter(), {fpr: [] for fpr in thresholds}
        for k in range(args.n):
            image = render_scene(FIRST_SEED + k, size, allow_anomalies=False).image
            anomaly = detector.detect(torch.from_numpy(image).permute(2, 0, 1).float() / 255, seed=k).anomaly
            for fpr, threshold in thresholds.items():
                above[fpr].append(float((anomaly > threshold).mean()))
        rates = ", ".join(f"above the {100 * fpr:g} % threshold ({thresholds[fpr]:.3f}) {100 * np.mean(v):.2f} % "
                          f"(per scene {' '.join(f'{100 * x:.1f}' for x in v)})" for fpr, v in above.items())
        print(f"{size[0]}x{size[1]}, {args.n} ID scenes (seeds {FIRST_SEED}..{FIRST_SEED + args.n - 1}): {rates}; "
              f"{time.perf_counter() - started:.0f} s", flush=True)


if __name__ == "__main__":
    main()
