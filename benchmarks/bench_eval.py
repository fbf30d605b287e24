"""Evaluation overhead vs detection time, and memory vs number of images.

    OMP_NUM_THREADS=1 python benchmarks/bench_eval.py [--model runs/default/model] [--size 64x80] [--maps 1000]

(1) Per-image evaluation overhead: writing one image's cached map + label, reading them back,
both histogram updates (weighted, unweighted) and both F1* frame evaluations — everything the
harness adds per image and method — against one detection (``Detector.detect``) with the given
model (50 DDIM steps, reverse guidance, default analysis). Target: < 5 %.
(2) Memory: 1,000 synthetic maps streamed through the metrics; peak traced memory (tracemalloc)
after 100 and after all maps, and the process's peak RSS. Flat = the two peaks agree.
(3) Bootstrap: 1,000 resamples of ``--maps`` images' per-image statistics (1,024-bin weighted
histograms, component tallies and sIoU / PPV sums) -> AP, trapezoid AUC-PR, AUROC, FPR95, F1*,
F1 at sIoU 0.25 / 0.5 / 0.75, mean sIoU and PPV per resample; seconds per method and kind.
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from anomsynth.eval.metrics import ComponentCounts, PixelHistogram, SizeRules, frame_components, pixel_weights  # noqa: E402


def synthetic(rng, h, w):
    label = rng.choice([3, 4, 7, 11], size=(h, w))
    y0, x0 = rng.integers(0, h - 12), rng.integers(0, w - 12)
    label[y0:y0 + 10, x0:x0 + 10] = 17
    anomaly = rng.random((h, w)).astype(np.float32) * 0.5 + (label == 17) * 0.4
    return anomaly, label


def per_image_overhead(h, w, repeats=50) -> float:
    from anomsynth.eval.cache import Cache
    from anomsynth.eval.datasets import Source  # noqa: F401  (import cost not counted)
    from anomsynth.eval.method_names import resolve

    rng = np.random.default_rng(0)
    table = np.ones(256)
    ood_table = np.zeros(256, bool)
    ood_table[17] = True
    with tempfile.TemporaryDirectory() as tmp:
        cache, method = Cache(Path(tmp)), resolve("ours")
        hw, hu = PixelHistogram(0, 1), PixelHistogram(0, 1)
        cw, cu = ComponentCounts(), ComponentCounts()
        rules = SizeRules.scaled(h, w)
        started = time.perf_counter()
        for k in range(repeats):
            anomaly, label = synthetic(rng, h, w)
            name = f"img{k}"
            cache.write({"name": name, "label": label.astype(np.uint8), "maps": {"ours": anomaly},
                         "timings": {"ours": {"edit": 1.0, "analysis": 0.1}}, "edits": {}}, {"ours": method})
            for _ in range(2):  # the report's two passes read the map twice
                a, _ = cache.load_map(method, name)
                lab = cache.load_label(name)
            ood, void = ood_table[lab], lab == 0
            wt = pixel_weights(lab, table, ood, void)
            hw.update(a, ood, wt)
            hu.update(a, ood, None)
            cw.update(frame_components(hw.bin_index(a) >= 40000, ood, void, wt, rules))
            cu.update(frame_components(hu.bin_index(a) >= 40000, ood, void, None, rules))
        return (time.perf_counter() - started) / repeats


def detection_time(model: str, h: int, w: int) -> float:
    import dataclasses

    import torch

    from anomsynth.pipeline import Detector, DetectorConfig, default_analysis

    detector = Detector(DetectorConfig(model=model, analysis=dataclasses.replace(default_analysis(), embedding="none")))
    image = torch.rand(3, h, w)
    detector.detect(image, seed=0)  # warm-up (model load)
    started = time.perf_counter()
    detector.detect(image, seed=1)
    return time.perf_counter() - started


def memory(n_maps: int, h: int, w: int) -> dict:
    rng = np.random.default_rng(1)
    hist = PixelHistogram(0, 1)
    counts = ComponentCounts()
    rules = SizeRules.scaled(h, w)
    tracemalloc.start()
    peaks = {}
    for k in range(1, n_maps + 1):
        anomaly, label = synthetic(rng, h, w)
        ood = label == 17
        hist.update(anomaly, ood)
        counts.update(frame_components(anomaly > 0.6, ood, label == 0, None, rules))
        if k in (100, n_maps):
            peaks[k] = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    return {"peak_traced_MiB": peaks, "ap": hist.average_precision(), "f1_star": counts.f1_star(),
            "max_rss_MiB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def bootstrap_seconds(n_images: int, resamples: int = 1000) -> float:
    """Seconds for the bootstrap figures of one method and kind over ``n_images``: AP, trapezoid,
    AUROC, FPR95 (pixel histograms), F1 per sIoU threshold -> F1*, F1 @0.25 / 0.5 / 0.75, mean
    sIoU and PPV (component tallies and sums)."""
    from anomsynth.eval import bootstrap as B

    rng = np.random.default_rng(2)
    per_image = rng.random((n_images, 2, B.COARSE_BINS))
    tallies = rng.integers(0, 5, size=(n_images, 3, 11))
    sums = rng.random((n_images, 4)) * 3
    started = time.perf_counter()
    counts = B.resample_counts(n_images, resamples, seed=0)
    pooled = B.pooled(counts, per_image)
    pos, neg = pooled[:, 0], pooled[:, 1]
    for figure in (B.average_precision_binned, B.auc_trapezoid_binned, B.auroc_binned, B.fpr_at_tpr_binned):
        B.interval(figure(pos, neg))
    f1 = B.f1_per_threshold_from_tallies(B.pooled(counts, tallies))
    for values in (f1.mean(-1), f1[:, 0], f1[:, 5], f1[:, -1]):
        B.interval(values)
    pooled_sums = B.pooled(counts, sums)
    B.interval(B.ratio_of_sums(pooled_sums[:, 0], pooled_sums[:, 1]))
    B.interval(B.ratio_of_sums(pooled_sums[:, 2], pooled_sums[:, 3]))
    return time.perf_counter() - started


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--model", default=None, help="model for the detection time (default: skip)")
    parser.add_argument("--detection-seconds", type=float, default=None, help="use this detection time instead")
    parser.add_argument("--size", default="64x80")
    parser.add_argument("--maps", type=int, default=1000)
    args = parser.parse_args()
    h, w = (int(v) for v in args.size.split("x"))
    overhead = per_image_overhead(h, w)
    print(f"evaluation overhead per image and method at {h}x{w}: {overhead * 1e3:.1f} ms")
    detect = args.detection_seconds or (detection_time(args.model, h, w) if args.model else None)
    if detect:
        print(f"detection (edit + analysis) per image: {detect:.2f} s -> overhead {100 * overhead / detect:.2f} %")
    result = memory(args.maps, h, w)
    print(
        f"memory over {args.maps} synthetic maps: peak traced {result['peak_traced_MiB']} MiB "
        f"(after 100 / all), max RSS {result['max_rss_MiB']:.0f} MiB; "
        f"AP {result['ap']:.3f}, F1* {result['f1_star']:.3f}"
    )
    for n in (200, args.maps):
        print(
            f"bootstrap (1,000 resamples, AP, trapezoid, AUROC, FPR95, F1*, F1 @0.25/0.5/0.75, sIoU, PPV) over {n} "
            "images: "
            f"{bootstrap_seconds(n):.2f} s per method"
        )


if __name__ == "__main__":
    main()
