"""Teaching tabs' redraw time at their defaults, on one thread: compute, figure, PNG.

    OMP_NUM_THREADS=1 python benchmarks/bench_teaching.py [--repeats 5]

A redraw is what a control change costs the server: run every guidance mode, draw the figure
and encode it as PNG (what Gradio does with a matplotlib figure), and build the table. The 2-D
tab's redraw also draws the step scrubber's figure at its default step; a scrubber move alone
costs only that figure. The last row is the 2-D redraw at 1000 samples per mode. Each part is
timed in wall seconds and in this process's CPU seconds, the median and the minimum over the
repeats after one warm-up (one thread: on a loaded shared machine the minimum CPU time is the
figure least touched by the others' load).
"""

from __future__ import annotations

import argparse
import io
import json
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from anomsynth.diffusion.toy2d import DEFAULT_PRESET, PRESETS  # noqa: E402
from anomsynth.ui.teaching import toy_comparison  # noqa: E402
from anomsynth.ui.teaching2d import mixture_comparison, trajectory_figure  # noqa: E402


def png(fig) -> int:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    return buffer.tell()


def timed(fn):
    wall, cpu = time.perf_counter(), time.process_time()
    value = fn()
    return value, time.perf_counter() - wall, time.process_time() - cpu


def redraw_1d() -> dict:
    (fig, _, _), w1, c1 = timed(toy_comparison)
    _, w2, c2 = timed(lambda: png(fig))
    return {"1-D compute+figure": (w1, c1), "1-D png": (w2, c2), "1-D redraw": (w1 + w2, c1 + c2)}


def redraw_2d(samples: int | None = None) -> dict:
    """The tab's defaults (``samples`` None: the tab's 500 per mode)."""
    components, y, lam, _ = PRESETS[DEFAULT_PRESET]
    extra = {} if samples is None else {"samples": samples}
    (fig, _, state), w1, c1 = timed(lambda: mixture_comparison(json.dumps(components), y[0], y[1], lam, **extra))
    _, w2, c2 = timed(lambda: png(fig))
    _, w3, c3 = timed(lambda: png(trajectory_figure(state, 25)))
    if samples is not None:
        return {f"2-D redraw with the scrubber's figure, {samples} samples": (w1 + w2 + w3, c1 + c2 + c3)}
    return {"2-D compute+figure": (w1, c1), "2-D png": (w2, c2), "2-D redraw (samples, table)": (w1 + w2, c1 + c2),
            "2-D scrubber figure+png": (w3, c3), "2-D redraw with the scrubber's figure": (w1 + w2 + w3, c1 + c2 + c3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    redraw_1d(), redraw_2d()  # warm-up: imports, caches, fonts
    runs = [{**redraw_1d(), **redraw_2d(), **redraw_2d(1000)} for _ in range(args.repeats)]
    print(f"load average {os.getloadavg()[0]:.2f}, {args.repeats} repeats, torch threads {torch.get_num_threads()}")
    print("| part | wall s, median | wall s, min | CPU s, median | CPU s, min |\n|---|---:|---:|---:|---:|")
    for key in runs[0]:
        wall, cpu = [r[key][0] for r in runs], [r[key][1] for r in runs]
        print(f"| {key} | {statistics.median(wall):.2f} | {min(wall):.2f} | {statistics.median(cpu):.2f} | "
              f"{min(cpu):.2f} |")


if __name__ == "__main__":
    main()
