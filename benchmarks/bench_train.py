"""Training throughput on CPU: steps per second of one training step, and the first losses.

    python benchmarks/bench_train.py --threads 1,2 --variants plain,channels_last,compile --steps 20
    python benchmarks/bench_train.py --tiny   # a smoke run: a toy network, one thread, 2 steps

Every variant trains the default architecture and batch (``TrainConfig()``) from the same seed on
the same random images, so the losses of the first steps must agree (up to float rounding of the
other kernels); the timing excludes the first ``--warmup`` steps (compilation, allocator warm-up).
Prints one JSON line per (threads, variant) and a markdown table. State the machine's load
(``uptime``) with any figure taken from it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from anomsynth.diffusion.train import TrainConfig, Trainer  # noqa: E402

TINY = dict(image_size=(16, 20), channels=(16, 32), attention_levels=(False, True), batch_size=4)


def measure(variant: str, threads: int, steps: int, warmup: int, run_dir: Path, tiny: bool = False) -> dict:
    """Steps/s (wall and process CPU) of ``steps`` timed steps after ``warmup``, and all losses."""
    torch.set_num_threads(threads)
    config = TrainConfig(steps=warmup + steps, **(TINY if tiny else {}))
    images = torch.randint(0, 256, (256, 3, *config.image_size), generator=torch.Generator().manual_seed(0),
                           dtype=torch.uint8)
    trainer = Trainer(config, images, run_dir, channels_last=variant in ("channels_last", "compile_cl"),
                      compile=variant.startswith("compile"))
    losses = [trainer.train_step() for _ in range(warmup)]
    wall, cpu = time.perf_counter(), time.process_time()
    losses += [trainer.train_step() for _ in range(steps)]
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return {"variant": variant, "threads": threads, "steps": steps, "steps_per_s": steps / wall,
            "cpu_s_per_step": cpu / steps, "losses": losses, "load": os.getloadavg()[0]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", default="1,2")
    parser.add_argument("--variants", default="plain,channels_last")
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--run-dir", default=None, help="scratch folder (default: a new temporary one)")
    parser.add_argument("--tiny", action="store_true", help="a smoke run: a toy network, 1 thread, 1 + 2 steps")
    args = parser.parse_args()
    if args.tiny:
        args.threads, args.variants, args.steps, args.warmup = "1", "plain,channels_last", 2, 1
    rows = []
    for threads in (int(t) for t in args.threads.split(",")):
        for variant in args.variants.split(","):
            row = measure(variant, threads, args.steps, args.warmup, Path(args.run_dir or tempfile.mkdtemp()),
                          args.tiny)
            rows.append(row)
            print(json.dumps(row), flush=True)
    reference = rows[0]["losses"]
    print("\n| threads | variant | steps/s | CPU s/step | max rel. loss diff vs first row | load (1 min) |")
    print("|---:|---|---:|---:|---:|---:|")
    for row in rows:
        diff = max(abs(a - b) / abs(b) for a, b in zip(row["losses"], reference))
        print(f"| {row['threads']} | {row['variant']} | {row['steps_per_s']:.3f} | {row['cpu_s_per_step']:.2f} | "
              f"{diff:.1e} | {row['load']:.2f} |")


if __name__ == "__main__":
    main()
