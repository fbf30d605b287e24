"""Costs of the instruments relative to one detect, on ONE thread, built-in model, 256x320 input.

    OMP_NUM_THREADS=1 python benchmarks/bench_explore.py [--image assets/examples/world-011-park.png] [--steps 50]
    python benchmarks/bench_explore.py --tiny   # every case once at a toy size: does it run (no figures)

Measured in one run: ``--repeats`` rounds over all cases after a warm-up detect (model loaded,
first-call costs paid); each case's fastest round counts (one round alone is noisy: a case run
first pays first-call costs the others do not).
Times are CPU seconds of this process (``time.process_time``: on one thread this is the work
done, and it does not count time lost to other jobs on a shared machine); wall seconds are
printed too. Two analysis settings: ``embedding none`` (what the instruments compute: the
like-for-like base) and the defaults (t-SNE included: what ``detect`` computes). Prints a
markdown table and a JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from anomsynth.analysis.score import flag_threshold  # noqa: E402
from anomsynth.diffusion.edit_config import EditConfig  # noqa: E402
from anomsynth.diffusion.inpaint import inpaint_images  # noqa: E402
from anomsynth.explore.anytime import detect_anytime  # noqa: E402
from anomsynth.explore.compare import compare_modes  # noqa: E402
from anomsynth.explore.uncertainty import detect_samples  # noqa: E402
from anomsynth.imageio import limit_side, load_image  # noqa: E402
from anomsynth.pipeline import Detector, DetectorConfig, default_analysis  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def timed(fn):
    cpu, wall = time.process_time(), time.perf_counter()
    out = fn()
    return out, time.process_time() - cpu, time.perf_counter() - wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--image", default=str(ROOT / "assets/examples/world-011-park.png"))
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=2, help="rounds over all cases; the fastest of each counts")
    parser.add_argument("--tiny", action="store_true",
                        help="a smoke run: the input downscaled to 80 px, 2 steps, 2 samples, one round")
    args = parser.parse_args()
    torch.set_num_threads(1)
    image = load_image(args.image)
    default_edit = EditConfig()  # 6 samples x 8 steps
    if args.tiny:
        image, args.steps, args.repeats = limit_side(image, 80), 2, 1
        default_edit = EditConfig(samples=2, steps=2)
    anytime_k = min(10, args.steps)
    edit = EditConfig(steps=args.steps, samples=1)  # the reference: one sample of 50 steps
    no_tsne = default_analysis()
    no_tsne.embedding = "none"
    base = Detector(DetectorConfig(edit=edit, analysis=no_tsne))
    full = Detector(DetectorConfig(edit=edit), denoiser=base.denoiser)
    default = Detector(DetectorConfig(edit=default_edit, analysis=no_tsne), denoiser=base.denoiser)
    base.detect(image)  # warm-up: model load, first calls
    full.detect(image)
    flagged = default.detect(image).anomaly  # the app's Inpaint button: the pixels >= the flag threshold
    flagged = torch.from_numpy(flagged >= flag_threshold(flagged))

    cases = {
        "detect": lambda: base.detect(image),
        "default": lambda: default.detect(image),
        "samples_4": lambda: detect_samples(base, image, 4),
        "compare_3": lambda: compare_modes(base, image, ["reverse", "forward", "mismatched"]),
        "anytime_10": lambda: detect_anytime(base, image, anytime_k),
        "detect_tsne": lambda: full.detect(image),
        "anytime_10_tsne": lambda: detect_anytime(full, image, anytime_k),
        "inpaint": lambda: inpaint_images(base.denoiser, [image], [flagged]),
    }
    rows, raw, walls, outputs = [], {}, {}, {}
    for _ in range(args.repeats):  # rounds over all cases; each case's fastest round counts
        for name, case in cases.items():
            outputs[name], cpu, wall = timed(case)
            if cpu < raw.get(name, float("inf")):
                raw[name], walls[name] = cpu, wall
    anytime = outputs["anytime_10"]
    wall_detect, wall_dt = walls["detect"], walls["detect_tsne"]

    # the final edit scored on the input as the detection prepared it, against anytime's final map
    preview = base.analyzer.analyze_edits(anytime.detection.prepared, [anytime.detection.edited_model],
                                          embedding="none").anomaly
    agreement = float(np.corrcoef(preview.ravel(), anytime.maps[-1].ravel())[0, 1])

    def ratio(a, b):
        return raw[a] / raw[b]

    rows.append(
        (
            f"the default detect (6 samples x 8 steps) vs one sample of {args.steps} steps",
            ratio("default", "detect"),
            "",
        )
    )
    rows.append(("`--samples 4` vs one detect (same analysis, no t-SNE)", ratio("samples_4", "detect"), "<= 3x"))
    rows.append(
        ("`compare` of reverse, forward, mismatched vs one (reverse) detect", ratio("compare_3", "detect"), "<= 3.2x")
    )
    rows.append(("`--anytime 10` vs detect, no t-SNE", ratio("anytime_10", "detect"), "<= 1.15x"))
    rows.append(("`--anytime 10` vs detect, defaults (t-SNE)", ratio("anytime_10_tsne", "detect_tsne"), "<= 1.15x"))
    rows.append((f"inpainting the flagged {100 * float(flagged.float().mean()):.1f}% (10 steps x 4 resamples) vs the "
                 "default detect", ratio("inpaint", "default"), ""))
    print(f"{image.shape[-2]}x{image.shape[-1]} input, one sample of {args.steps} DDIM steps (unless said), "
          f"reverse guidance, the default analysis ({DetectorConfig().analysis.features}); one thread")
    print(f"one detect: {raw['detect']:.2f} CPU s ({wall_detect:.2f} s wall) without t-SNE, "
          f"{raw['detect_tsne']:.2f} CPU s ({wall_dt:.2f} s wall) with\n")
    print("| case | CPU seconds | ratio | target |")
    print("|---|---:|---:|---:|")
    seconds = [
        raw["default"],
        raw["samples_4"],
        raw["compare_3"],
        raw["anytime_10"],
        raw["anytime_10_tsne"],
        raw["inpaint"],
    ]
    for (name, r, target), s in zip(rows, seconds):
        print(f"| {name} | {s:.2f} | {r:.2f}x | {target} |")
    print(f"\npreview scoring vs exact on the final edit: correlation {agreement:.3f}")
    print(json.dumps({"cpu_seconds": raw, "wall_seconds": walls, "repeats": args.repeats,
                      "preview_correlation": agreement}))


if __name__ == "__main__":
    main()
