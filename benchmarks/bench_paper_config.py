"""CPU time of the paper's configuration: the authors' Unet at 176x216 and MaskCLIP (ViT-B/16).

Run:  python benchmarks/bench_paper_config.py [--threads 2] [--steps 1,2,4] [--repeats 2]
      python benchmarks/bench_paper_config.py --tiny   # a smoke run: one thread, one timed step, 1-step maps

Both networks are built at their real architectures with random weights (speed does not depend
on the weights): the authors' RUGD Unet (denoising-diffusion-pytorch 1.11.0's, dim 64, mults
1,2,4,8, 176x216, pred_v, sigmoid, T = 1000; our UnetV1) and open_clip ViT-B-16 through the
project's ``maskclip`` feature path. Prints

1. one reverse step at 176x216: unguided, ``reverse-approx`` (one forward) and ``reverse`` (forward
   + backward through the Unet), DDIM, guidance at x_t;
2. one anomaly map end to end on a 550x688 input (the RUGD frame size) through the Detector the
   ``detect`` command uses: ``reverse-approx``, N DDIM steps from t_start 600, one sample, MaskCLIP
   features; with the analysis defaults (superpixel segments at 4 scales, bilateral upsampling of
   the 512-channel features) and with the cheapest analysis (no segments, bilinear upsampling);

with wall seconds and the process's CPU seconds (on a busy machine the wall time grows, the CPU
time much less; divide it by the threads for an idle machine's wall time), then a last line
summarising the cheapest map against the goal of 60 s on 2 cores.
"""

from __future__ import annotations

import argparse
import logging
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from anomsynth.analysis.analyze import Analyzer  # noqa: E402
from anomsynth.analysis.analyzer_config import AnalyzerConfig  # noqa: E402
from anomsynth.analysis.features import CLIP_ARCH, ClipFeatures  # noqa: E402
from anomsynth.diffusion.ddpm_checkpoints import AUTHORS_PRESETS, V1_TYPE  # noqa: E402
from anomsynth.diffusion.ddpm_v1_unet import UnetV1  # noqa: E402
from anomsynth.diffusion.denoiser import Denoiser  # noqa: E402
from anomsynth.diffusion.edit_config import EditConfig, SamplerConfig  # noqa: E402
from anomsynth.diffusion.guidance import lam_from_strength  # noqa: E402
from anomsynth.diffusion.noise_schedule import NoiseSchedule  # noqa: E402
from anomsynth.diffusion.sampler import guided_steps  # noqa: E402
from anomsynth.pipeline import Detector, DetectorConfig  # noqa: E402

GOAL_S = 60.0
INPUT_SIZE = (550, 688)  # RUGD frames


def authors_denoiser(device: str) -> Denoiser:
    """The authors' RUGD model's architecture and schedule, random weights."""
    settings = AUTHORS_PRESETS["authors-rugd"]
    kwargs = {"dim": settings.dim, "dim_mults": list(settings.dim_mults)}
    torch.manual_seed(0)
    schedule = NoiseSchedule.named(settings.beta_schedule, settings.timesteps)
    denoiser = Denoiser(UnetV1(**kwargs), schedule, "v", settings.image_size, True, {"type": V1_TYPE, "kwargs": kwargs},
                        "the authors' RUGD architecture, random weights")
    return denoiser.to(device).eval().requires_grad_(False)


def maskclip(device: str) -> ClipFeatures:
    """open_clip ViT-B-16 (QuickGELU, as OpenAI's weights) with random weights, MaskCLIP's path."""
    import open_clip

    logging.disable(logging.WARNING)
    try:
        model = open_clip.create_model(CLIP_ARCH, pretrained=None, force_quick_gelu=True)
    finally:
        logging.disable(logging.NOTSET)
    return ClipFeatures(model.visual, maskclip=True, device=device)


class Clock:
    """Wall and process-CPU seconds of a block."""

    def __enter__(self):
        self.wall, self.cpu = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall, self.cpu = time.perf_counter() - self.wall, time.process_time() - self.cpu


def time_step(denoiser: Denoiser, guidance: str, repeats: int, device: str) -> tuple[float, float]:
    """Median (wall, CPU) seconds of one DDIM step at x_t from t = 600 (after one untimed step)."""
    x_in = torch.rand(1, 3, *denoiser.image_size, device=device) * 2 - 1
    lam = lam_from_strength(1e4, x_in[0].numel())
    config = SamplerConfig(guidance=guidance, lam=lam, sampler="ddim", steps=repeats + 1, t_start=600)
    walls, cpus = [], []
    steps = guided_steps(denoiser, x_in, config, [0])
    next(steps)
    for _ in range(repeats):
        with Clock() as clock:
            next(steps)
            if device.startswith("cuda"):
                torch.cuda.synchronize()
        walls.append(clock.wall)
        cpus.append(clock.cpu)
    return statistics.median(walls), statistics.median(cpus)


def time_map(detector: Detector, image: torch.Tensor, steps: int) -> dict:
    """One map end to end (edit + analysis) -> wall, CPU and the detector's stage timings."""
    run = detector.with_edit(steps=steps)
    with Clock() as clock:
        detection = run.detect(image)
    assert detection.anomaly.shape == INPUT_SIZE
    return {"wall": clock.wall, "cpu": clock.cpu, "edit": detection.timings["edit"],
            "analysis": detection.timings["analysis"], "stages": detection.analysis.timings}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", default="1,4", help="DDIM steps of the end-to-end maps")
    parser.add_argument("--repeats", type=int, default=2, help="timed steps per guidance mode")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--tiny", action="store_true", help="a smoke run: one thread, one timed step, 1-step maps")
    args = parser.parse_args()
    if args.tiny:
        args.threads, args.steps, args.repeats = 1, "1", 1
    torch.set_num_threads(args.threads)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {args.device}, "
          f"{os.cpu_count()} CPUs, 1-min load average {load:.1f} at start\n")
    with Clock() as build:
        denoiser = authors_denoiser(args.device)
        features = maskclip(args.device)
    unet_m = sum(p.numel() for p in denoiser.parameters()) / 1e6
    clip_m = sum(p.numel() for p in features.model.parameters()) / 1e6
    print(f"built the authors' Unet ({unet_m:.1f} M parameters) and MaskCLIP ViT-B/16 ({clip_m:.1f} M) "
          f"in {build.wall:.1f} s\n")

    print("| one reverse step at 176x216 (DDIM, at x_t) | wall s | CPU s |")
    print("|---|---:|---:|")
    step_times = {}
    for guidance, what in (("none", "unguided (forward)"), ("reverse-approx", "reverse-approx (forward)"),
                           ("reverse", "reverse (forward + backward)")):
        step_times[guidance] = time_step(denoiser, guidance, args.repeats, args.device)
        print(f"| {what} | {step_times[guidance][0]:.2f} | {step_times[guidance][1]:.2f} |")

    edit = EditConfig(guidance="reverse-approx", strength=1e4, samples=1)
    variants = {  # analysis settings -> Detector sharing the denoiser and MaskCLIP
        name: Detector(DetectorConfig(model="authors-rugd", device=args.device, edit=edit), denoiser=denoiser,
                       analyzer=Analyzer(AnalyzerConfig(features="maskclip", segments=segments, upsample=up,
                                                        embedding="none", device=args.device), extractor=features))
        for name, segments, up in (("superpixels, bilateral", "superpixel", "bilateral"),
                                   ("no segments, bilinear", "none", "bilinear"))}
    image = torch.rand(3, *INPUT_SIZE, generator=torch.Generator().manual_seed(0))
    print(f"\n| one map, {INPUT_SIZE[0]}x{INPUT_SIZE[1]} input, reverse-approx, 1 sample, t_start 600 | "
          "wall s | CPU s | edit s | analysis s |")
    print("|---|---:|---:|---:|---:|")
    maps = {}
    runs = [(1, "superpixels, bilateral")] + [(int(s), "no segments, bilinear") for s in args.steps.split(",")]
    for steps, variant in runs:
        maps[steps, variant] = m = time_map(variants[variant], image, steps)
        print(f"| {steps} DDIM step{'s' if steps > 1 else ''}, {variant} | {m['wall']:.1f} | {m['cpu']:.1f} | "
              f"{m['edit']:.1f} | {m['analysis']:.1f} |")
    stages = ", ".join(f"{k} {v:.1f}" for k, v in maps[1, "superpixels, bilateral"]["stages"].items() if v >= 0.05)
    print(f"\nanalysis stages with superpixels and bilateral upsampling (wall s): {stages}")
    load_end = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    cheapest = min(maps, key=lambda key: maps[key]["cpu"])
    m = maps[cheapest]
    idle = m["cpu"] / args.threads
    verdict = "meets" if m["wall"] <= GOAL_S else ("would meet on an idle machine" if idle <= GOAL_S else "misses")
    print(f"\nsummary: one map with the authors' Unet (176x216) + MaskCLIP ViT-B/16 (reverse-approx, "
          f"{cheapest[0]} DDIM step(s), 1 sample, {cheapest[1]}): {m['wall']:.1f} s wall, {m['cpu']:.1f} s CPU "
          f"(~{idle:.1f} s idle on {args.threads} threads) -> {verdict} the {GOAL_S:.0f} s goal; "
          f"reverse step {step_times['reverse'][0]:.1f} s, reverse-approx "
          f"{step_times['reverse-approx'][0]:.1f} s; load average {load:.1f} -> {load_end:.1f}")


if __name__ == "__main__":
    main()
