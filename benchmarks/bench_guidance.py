"""Speed of guided vs. unguided reverse steps, per guidance mode and evaluation point.

Run:  python benchmarks/bench_guidance.py [--threads N] [--sizes 64x64,128x128] [--repeats 5]
      python benchmarks/bench_guidance.py --tiny   # a smoke run: 32x32, one repeat, a 3-step edit

Uses the default model's architecture with random weights (speed does not depend on the
weights). Prints a markdown table of ms per step and the ratio to an unguided step measured in
the same run, a whole 50-step DDIM edit, and a batch of 4 against a batch of 1. Guidance at x_t
is timed with DDIM; at the mean with DDPM over every timestep (the only sampler allowed there).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from anomsynth.diffusion.edit import edit_images  # noqa: E402
from anomsynth.diffusion.edit_config import EditConfig, SamplerConfig  # noqa: E402
from anomsynth.diffusion.guidance import lam_from_strength  # noqa: E402
from anomsynth.diffusion.sampler import guided_steps  # noqa: E402
from anomsynth.diffusion.train import TrainConfig, new_denoiser  # noqa: E402

MODES = ("reverse", "reverse-approx", "forward", "mismatched")
TARGETS = {("reverse", "x_t"): 3.0, ("reverse-approx", "x_t"): 1.2, ("reverse", "mean"): 4.0,
           ("reverse-approx", "mean"): 2.2}


def time_steps(denoiser, x_in, config: SamplerConfig, steps: int, repeats: int) -> float:
    """Median seconds per reverse step over ``repeats`` runs of ``steps`` steps (after a warm-up)."""
    times = []
    for r in range(repeats + 1):
        iterator = guided_steps(denoiser, x_in, config, list(range(x_in.shape[0])))
        next(iterator)  # the first step includes set-up; not timed
        start = time.perf_counter()
        for _ in range(steps):
            next(iterator)
        if r:
            times.append((time.perf_counter() - start) / steps)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--sizes", default="64x64,128x128")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--edit-steps", type=int, default=50, help="DDIM steps of the whole edit timed last")
    parser.add_argument("--tiny", action="store_true", help="a smoke run: 32x32, 1 repeat of 1 step, a 3-step edit")
    args = parser.parse_args()
    if args.tiny:
        args.sizes, args.repeats, args.steps, args.edit_steps = "32x32", 1, 1, 3
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, CPU\n")
    for size_text in args.sizes.split(","):
        size = tuple(int(v) for v in size_text.split("x"))
        denoiser = new_denoiser(TrainConfig(image_size=size)).eval().requires_grad_(False)
        x_in = torch.rand(1, 3, *size) * 2 - 1
        lam = lam_from_strength(1e4, x_in[0].numel())
        base = dict(sampler="ddim", steps=args.steps + 2, t_start=500, lam=lam)
        at_mean = dict(sampler="ddpm", steps=None, t_start=args.steps + 2, lam=lam)  # every timestep
        with torch.no_grad():
            unguided = time_steps(denoiser, x_in, SamplerConfig(guidance="none", **base), args.steps, args.repeats)
        print(f"### {size[0]}x{size[1]}: unguided step {unguided * 1e3:.1f} ms\n")
        print("| mode | evaluated at | ms / step | ratio to unguided | target |")
        print("|---|---|---:|---:|---:|")
        for at in ("x_t", "mean"):
            for mode in MODES:
                config = SamplerConfig(guidance=mode, evaluate_at=at, **(base if at == "x_t" else at_mean))
                with torch.no_grad():
                    seconds = time_steps(denoiser, x_in, config, args.steps, args.repeats)
                target = TARGETS.get((mode, at))
                print(f"| {mode} | {at} | {seconds * 1e3:.1f} | {seconds / unguided:.2f}x | "
                      f"{f'<= {target:.1f}x' if target else ''} |")
        x4 = x_in.expand(4, -1, -1, -1).contiguous()
        for mode in ("none", "reverse"):
            config = SamplerConfig(guidance=mode, evaluate_at="x_t", **base)
            with torch.no_grad():
                one = time_steps(denoiser, x_in, config, args.steps, args.repeats)
                four = time_steps(denoiser, x4, config, args.steps, args.repeats)
            print(f"| batch of 4 vs 1 ({mode}) | x_t | {four * 1e3:.1f} | {four / one:.2f}x of batch 1 | <= 2.5x |")
        image = torch.rand(3, *size)
        start = time.perf_counter()
        edit_images(denoiser, [image], EditConfig(guidance="reverse", sampler="ddim", steps=args.edit_steps,
                                                  evaluate_at="x_t"))
        whole_xt = time.perf_counter() - start
        print(f"\nwhole {args.edit_steps}-step DDIM edit with reverse guidance at x_t: {whole_xt:.2f} s\n")


if __name__ == "__main__":
    main()
