"""CPU time and peak memory of the paper's feature stack at its real architectures (random weights).

One 550x688 input (RUGD's frame size). Each part runs in a fresh subprocess, so its peak memory
(the process's maximum resident set) is its own:

* ``maskclip``: open_clip ViT-B-16 (OpenAI architecture), MaskCLIP's value path, 224x224 -> (512, 14, 14);
* ``maskclip-448``: the same at 448x560 -> (512, 28, 35);
* ``jbu``: FeatUp's JBU stack for MaskCLIP (4 learned 2x stages, 14 -> 224, then to 550x688);
* ``sam-vit-b`` / ``sam-vit-h``: SAM's automatic masks (the project's SamSettings: 16 points per
  side, the image downscaled to a 512 long side; SAM itself works at 1024x1024). Random weights
  give few masks that pass SAM's filters, so the post-processing of real masks is not counted.

    python benchmarks/bench_feature_stack.py --threads 2 --out bench-feature-stack.json

Prints a table (build = making the network with random weights; run = one image, median of
``--repeats``; CPU = process CPU seconds of one run, all threads) and the machine's load.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import resource
import statistics
import subprocess
import sys
import time

PARTS = ("maskclip", "maskclip-448", "jbu", "sam-vit-b", "sam-vit-h")
H, W = 550, 688


def make_image():
    import torch

    g = torch.Generator().manual_seed(0)
    return torch.rand(3, H, W, generator=g)


def build(part: str):
    """The part's network (random weights) and a function running it on one image."""
    import torch

    if part.startswith("maskclip"):
        import open_clip

        from anomsynth.analysis.features import ClipFeatures

        logging.disable(logging.WARNING)
        visual = open_clip.create_model("ViT-B-16", pretrained=None, force_quick_gelu=True).visual
        logging.disable(logging.NOTSET)
        extractor = ClipFeatures(visual, maskclip=True, input_size=(448, 560) if part.endswith("448") else (224, 224))
        return lambda image: tuple(extractor(image[None]).shape)
    if part == "jbu":
        from anomsynth.analysis.upsample import JBUStack, upsample

        stack = JBUStack(learned=True, feat_dim=512).eval()
        features = torch.randn(1, 512, 14, 14)
        return lambda image: tuple(upsample(features, image[None], "jbu", upsampler=stack).shape)
    if part.startswith("sam-"):
        from anomsynth.analysis.segments import SamSettings, build_sam, sam_masks

        sam = build_sam(part[4:].replace("-", "_"))
        return lambda image: tuple(sam_masks(image, sam, SamSettings()).shape)
    raise SystemExit(f"unknown part {part!r}; choose from {', '.join(PARTS)}")


def run_one(part: str, threads: int, repeats: int) -> dict:
    import torch

    torch.set_num_threads(threads)
    started = time.perf_counter()
    runner = build(part)
    built = time.perf_counter() - started
    image = make_image()
    walls, cpus, shape = [], [], None
    with torch.inference_mode():
        for _ in range(repeats):
            wall, cpu = time.perf_counter(), time.process_time()
            shape = runner(image)
            walls.append(time.perf_counter() - wall)
            cpus.append(time.process_time() - cpu)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"part": part, "threads": threads, "build_s": round(built, 2), "run_s": round(statistics.median(walls), 2),
            "cpu_s": round(statistics.median(cpus), 2), "runs": [round(w, 2) for w in walls],
            "output_shape": list(shape), "peak_rss_mb": round(peak_mb)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parts", default=",".join(PARTS))
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--one", default=None, help=argparse.SUPPRESS)  # run one part in this process
    parser.add_argument("--out", default=None, help="write the results as JSON here")
    args = parser.parse_args()
    if args.one:
        print(json.dumps(run_one(args.one, args.threads, args.repeats)))
        return
    results = []
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([os.getcwd(), os.environ.get("PYTHONPATH", "")])}
    for part in args.parts.split(","):
        load_before = os.getloadavg()[0]
        done = subprocess.run([sys.executable, __file__, "--one", part, "--threads", str(args.threads),
                               "--repeats", str(args.repeats)], capture_output=True, text=True, env=env)
        if done.returncode != 0:
            print(done.stderr[-2000:], file=sys.stderr)
            raise SystemExit(f"{part} failed")
        result = json.loads(done.stdout.strip().splitlines()[-1])
        result["load_1min_before"] = round(load_before, 2)
        results.append(result)
        print(f"{part:13s} build {result['build_s']:7.2f} s  run {result['run_s']:7.2f} s  "
              f"cpu {result['cpu_s']:7.2f} s  "
              f"peak {result['peak_rss_mb']:6d} MB  out {tuple(result['output_shape'])}  load {load_before:.1f}",
              flush=True)
    print(f"cores {os.cpu_count()}, threads {args.threads}, load average now {os.getloadavg()}")
    if args.out:
        with open(args.out, "w") as handle:
            json.dump({"results": results, "cores": os.cpu_count(), "load_after": os.getloadavg()}, handle, indent=1)


if __name__ == "__main__":
    main()
