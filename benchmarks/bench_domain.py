"""The domain check's cost on one thread: one verdict, in wall and CPU seconds, at several input sizes.

    OMP_NUM_THREADS=1 python benchmarks/bench_domain.py [--repeats 20]

Times :func:`anomsynth.domain.check_domain` with the built-in model on a bundled example and on a
photo scikit-image ships, each at its own size and upscaled: the resize to the model's 64x80, one
network call on four noisy copies, five blurs, the patch colours, the logistic model, the domain
nets and the detail net (at the input's own size, at most 512x640 pixels). Reading the file is not
included. Median and minimum over the repeats after one warm-up (on a loaded
shared machine the minimum CPU time is the figure least touched by the others' load).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from anomsynth.diffusion.loaders import DEFAULT_MODEL_DIR, load_model  # noqa: E402
from anomsynth.domain import check_domain, load_domain_calibration  # noqa: E402
from anomsynth.imageio import load_image, resize  # noqa: E402


def images() -> dict:
    """``{name: (3, H, W)}``: an example and a photo, as they are and upscaled."""
    import skimage.data

    example = load_image(ROOT / "assets" / "examples" / "world-011-park.png")
    cat = torch.from_numpy(skimage.data.chelsea().astype(np.float32) / 255).permute(2, 0, 1)
    return {"example 256x320": example, "example 1024x1280": resize(example, (1024, 1280)),
            "photo 300x451": cat, "photo 1200x1804": resize(cat, (1200, 1804))}


def timed(call, repeats: int) -> dict:
    call()  # warm-up
    wall, cpu = [], []
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        call()
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - c)
    return {"wall_median_s": round(statistics.median(wall), 4), "cpu_median_s": round(statistics.median(cpu), 4),
            "cpu_min_s": round(min(cpu), 4)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--json", default=None, help="write the numbers here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    denoiser, calibration = load_model("default"), load_domain_calibration(DEFAULT_MODEL_DIR)
    rows = {}
    print(f"domain check, built-in model, {torch.get_num_threads()} thread, {args.repeats} repeats, load "
          f"{os.getloadavg()[0]:.2f}")
    print("| input | verdict | wall median s | CPU median s | CPU min s |\n|---|---|---:|---:|---:|")
    for name, image in images().items():
        report = check_domain(image, denoiser, calibration)
        rows[name] = {"in_domain": report.in_domain, **timed(lambda image=image: check_domain(image, denoiser,
                                                                                              calibration),
                                                             args.repeats)}
        r = rows[name]
        print(f"| {name} | {'in' if report.in_domain else 'OUT'} | {r['wall_median_s']:.3f} | {r['cpu_median_s']:.3f} "
              f"| {r['cpu_min_s']:.3f} |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
