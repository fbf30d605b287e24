"""Scaling probe at equal compute: which network learns the world fastest per CPU-minute.

    OMP_NUM_THREADS=1 python experiments/scaling_probe.py --world64 W64 --world96 W96 \\
        --candidates base,wide --cpu-minutes 20 --out RUNS --log RUNS/probe-a.jsonl
    python experiments/scaling_probe.py --plot RUNS/probe-a.jsonl,RUNS/probe-b.jsonl --figure FIG.png

W64 and W96 are worlds of the same seed at 64x80 and 96x120 (``python -m anomsynth world``); their
scenes are the same, rendered at each size. Each candidate trains from scratch on one thread with
``TrainConfig``'s defaults except its architecture. The candidates of one process take turns in
slices of ``--slice`` CPU-minutes (process CPU time of training steps only), so at every moment all
have had the same compute, and a run stopped early (``--stop-at``, a UTC time) still compares
equals. After each slice the EMA model's validation x0 error is logged: the first ``--n-val``
world-val frames, t = 450, 550, 650 (the band 350 < t <= 650 where edits start), one fixed noise
draw per (frame, t), the MSE of the clamped mu0(x_t) to x0 in [-1, 1], measured at 64x80 (a 96x120
model's prediction and target both downsampled) so that every candidate is on one scale.
``--plot`` draws all curves with a power-law fit each (err = a * cpu_min^-k on the second half of
the points after the learning-rate warm-up) and prints where each fit reaches the built-in model's error.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from anomsynth.data.rugd import RUGDDataset  # noqa: E402
from anomsynth.diffusion.noise_schedule import alpha_bar_at, q_sample  # noqa: E402
from anomsynth.diffusion.train import TrainConfig, Trainer, find_images, load_training_images  # noqa: E402
from anomsynth.imageio import resize, to_model_range  # noqa: E402

BAND_T = (450, 550, 650)
COMMON = (64, 80)
HISTORY = (  # the built-in model's runs (docs/experiments/model-history.md): steps, x0 MSE 350 < t <= 650 there
    ("v1", 2542, 0.0297),  # today's architecture and probe recipe (uniform loss, constant 3e-4), 10,000 images
    ("v2", 2542 + 2700, 0.0254),  # v1 + 2,700 min-SNR-5 cosine-lr steps
    ("v3", 2542 + 2700 + 2800, 0.0244),  # v2 + 2,800 more: the built-in model
)
CANDIDATES = {  # name -> (image size, channels, layers per block)
    "base": ((64, 80), (32, 64, 128, 128), 1),
    "wide": ((64, 80), (64, 128, 256, 256), 1),
    "deep": ((64, 80), (32, 64, 128, 128), 2),
    "hires": ((96, 120), (32, 64, 128, 128), 1),
}


def validation_set(root: Path, n: int, seed: int = 0) -> tuple[torch.Tensor, dict[int, torch.Tensor]]:
    """(images (n, 3, H, W) in [-1, 1], {t: fixed noise like images}) of the first n world-val frames."""
    dataset = RUGDDataset(root, ["world-val"])
    images = to_model_range(torch.stack([dataset[k].image for k in range(min(n, len(dataset)))]))
    generator = torch.Generator().manual_seed(seed)
    return images, {t: torch.randn(images.shape, generator=generator) for t in BAND_T}


def band_x0_error(denoiser, images: torch.Tensor, noise: dict[int, torch.Tensor], batch: int = 32) -> dict:
    """Mean x0 MSE over BAND_T at COMMON size ("x0_band") and at the model's own size ("x0_native")."""
    common, native = [], []
    with torch.inference_mode():
        for t in BAND_T:
            for start in range(0, len(images), batch):
                x0, eps = images[start:start + batch], noise[t][start:start + batch]
                x_t = q_sample(x0, eps, alpha_bar_at(denoiser.schedule, t - 1))
                pred = denoiser.predict(x_t, t - 1).x0.clamp(-1, 1)
                native.append(((pred - x0) ** 2).flatten(1).mean(1))
                small = [resize((v + 1) / 2, COMMON) * 2 - 1 for v in (pred, x0)]
                common.append(((small[0] - small[1]) ** 2).flatten(1).mean(1))
    return {"x0_band": float(torch.cat(common).mean()), "x0_native": float(torch.cat(native).mean())}


def make_trainers(names, args) -> dict:
    """{name: (trainer, validation images, noise)} for the candidates, each from scratch, seed 0."""
    out = {}
    for name in names:
        size, channels, layers = CANDIDATES[name]
        root = Path(args.world64 if size == (64, 80) else args.world96)
        config = TrainConfig(image_size=size, channels=channels, attention_levels=(False, False, False, True),
                             layers_per_block=layers, warmup_steps=args.warmup_steps, steps=10**9, seed=0)
        images = load_training_images(find_images(root), size, progress=False)
        trainer = Trainer(config, images, Path(args.out) / name, channels_last=args.channels_last)
        params = sum(p.numel() for p in trainer.model.network.parameters())
        out[name] = (trainer, *validation_set(root, args.n_val), params)
    return out


def train_slice(trainer: Trainer, cpu_s: float) -> tuple[float, float]:
    """Train until ``cpu_s`` more seconds of process CPU time are spent -> (cpu seconds, last loss)."""
    start = time.process_time()
    loss = float("nan")
    while time.process_time() - start < cpu_s:
        loss = trainer.train_step()
    return time.process_time() - start, loss


def run(args) -> None:
    torch.set_num_threads(args.threads)
    stop_at = dt.datetime.fromisoformat(args.stop_at).replace(tzinfo=dt.timezone.utc) if args.stop_at else None
    names = args.candidates.split(",")
    trainers = make_trainers(names, args)
    spent = dict.fromkeys(names, 0.0)
    log = Path(args.log)
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("a") as f:
        def record(name, loss):
            trainer, images, noise, params = trainers[name]
            row = {"candidate": name, "params": params, "step": trainer.step, "cpu_min": spent[name] / 60,
                   "loss": loss, "time": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
                   "load": os.getloadavg()[0], **band_x0_error(trainer.ema, images, noise)}
            f.write(json.dumps(row) + "\n")
            f.flush()
            print(json.dumps(row), flush=True)

        for name in names:
            record(name, float("nan"))
        while min(spent.values()) < 60 * args.cpu_minutes:
            if stop_at and dt.datetime.now(dt.timezone.utc) >= stop_at:
                print(f"stopped at {stop_at} (wall-clock limit)", flush=True)
                break
            for name in names:
                cpu, loss = train_slice(trainers[name][0], 60 * args.slice)
                spent[name] += cpu
                record(name, loss)
    for name in names:
        trainer = trainers[name][0]
        trainer.run_dir.mkdir(parents=True, exist_ok=True)
        trainer.save_checkpoint()
        trainer.export(trainer.run_dir / "model", {"training": {"step": trainer.step, "cpu_min": spent[name] / 60}})


def power_fit(cpu: list[float], err: list[float]) -> tuple[float, float]:
    """(a, k) of err = a * cpu^-k, least squares in log-log."""
    x, y = torch.tensor(cpu).log(), torch.tensor(err).log()
    slope = float(((x - x.mean()) * (y - y.mean())).sum() / ((x - x.mean()) ** 2).sum())
    return float((y.mean() - slope * x.mean()).exp()), -slope


def cpu_minutes_to(a: float, k: float, target: float) -> float:
    """CPU-minutes at which err = a * cpu^-k reaches ``target`` (inf for a curve that does not fall)."""
    return (a / target) ** (1 / k) if k > 0 else float("inf")


def plot(args) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for path in args.plot.split(",") for line in Path(path).read_text().splitlines()]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    summary, fitted = {}, False
    goal = sorted(float(g) for g in args.goal.split(",")) if args.goal else None
    grid = torch.logspace(-0.5, 5.5 if goal else 3.5, 80)

    def reach(a: float, slope: float) -> dict:  # where a fit meets v3's error (and the goal's band)
        out = {"a": a, "k": slope, "cpu_min_to_reference": cpu_minutes_to(a, slope, args.reference)}
        return {**out, "cpu_min_to_goal": [cpu_minutes_to(a, slope, g) for g in goal]} if goal else out

    for k, name in enumerate(dict.fromkeys(r["candidate"] for r in rows)):
        points = [(r["cpu_min"], r["x0_band"]) for r in rows if r["candidate"] == name and r["cpu_min"] > 0]
        if not points:
            continue
        cpu, err = zip(*points)
        color = f"C{k}"
        params = next(r["params"] for r in rows if r["candidate"] == name)
        ax.plot(cpu, err, "o-", color=color, label=f"{name} ({params / 1e6:.1f} M)")
        tail = [(r["cpu_min"], r["x0_band"]) for r in rows
                if r["candidate"] == name and r["step"] >= args.warmup_steps]
        tail = tail[len(tail) // 2:]
        if len(tail) < 2:  # no fit to a curve still in (or just out of) its learning-rate warm-up
            summary[name] = {"last_cpu_min": cpu[-1], "last_x0_band": err[-1], "fit": None}
            continue
        a, slope = power_fit(*zip(*tail))
        fitted = True
        ax.plot(grid, a * grid ** -slope, ":", color=color, alpha=0.7)
        summary[name] = {"last_cpu_min": cpu[-1], "last_x0_band": err[-1], **reach(a, slope)}
    ax.axhline(args.reference, color="k", lw=1, ls="--", label=f"built-in v3 ({args.reference:.4f})")
    base = [r for r in rows if r["candidate"] == "base" and r["step"] > 0]
    if base:  # history on the probe's axes: steps at base's CPU cost per step, errors scaled to this metric
        per_step = base[-1]["cpu_min"] / base[-1]["step"]
        scale = args.reference / HISTORY[-1][2]
        xs, ys = [steps * per_step for _, steps, _ in HISTORY], [err * scale for *_, err in HISTORY]
        ax.plot(xs, ys, "k*", ms=9, label="built-in v1, v2, v3 (history, converted)")
        for (name, *_), x, y in zip(HISTORY, xs, ys):
            ax.annotate(name, (x, y), textcoords="offset points", xytext=(4, 4), fontsize=8)
        summary["history"] = {"cpu_min_per_step": per_step, "cpu_min": xs, "x0_band": ys}
        points = [(r["cpu_min"], r["x0_band"]) for r in base if r["step"] >= args.warmup_steps]
        if len(points) >= 4:  # base's tail and v1 (its recipe, run longer): one law
            a, slope = power_fit(*zip(*(points[len(points) // 2:] + [(xs[0], ys[0])])))
            summary["base+v1"] = reach(a, slope)
            ax.plot(grid, a * grid ** -slope, "k-.", lw=1, alpha=0.6, label="base + v1, one power law")
    if goal:  # the x0 error the AP goal would need, read off the model's history (docs/experiments/scaling-probe.md)
        ax.axhspan(goal[0], goal[1], color="tab:green", alpha=0.15, label="x0 error the AP goal would need")
    ax.set(xscale="log", yscale="log", xlabel="training CPU-minutes (one thread)",
           ylabel="validation x0 MSE, 350 < t ≤ 650",
           title="Scaling probe at equal compute" + (" (dotted: power-law fits)" if fitted else ""))
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.figure, dpi=120)
    print(json.dumps(summary, indent=1))


def reference(args) -> None:
    """The built-in model's x0_band on the same validation frames and noise."""
    from anomsynth.diffusion.loaders import load_model

    torch.set_num_threads(args.threads)
    images, noise = validation_set(Path(args.world64), args.n_val)
    print(json.dumps({"model": args.reference_model, **band_x0_error(load_model(args.reference_model), images, noise)}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--world64", default="data/probe-world64")
    parser.add_argument("--world96", default="data/probe-world96")
    parser.add_argument("--candidates", default="base,wide,deep,hires")
    parser.add_argument("--cpu-minutes", type=float, default=20.0)
    parser.add_argument("--slice", type=float, default=1.0, help="CPU-minutes per turn (and between evaluations)")
    parser.add_argument("--n-val", type=int, default=32)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--warmup-steps", type=int, default=TrainConfig().warmup_steps,
                        help="learning-rate warm-up steps (TrainConfig's 200 keeps the slower candidates inside it "
                             "for a short budget); --plot fits power laws only to points after it")
    parser.add_argument("--channels-last", action="store_true")
    parser.add_argument("--stop-at", default=None, help="UTC wall-clock time (ISO) to stop at, e.g. 2026-12-18T06:55")
    parser.add_argument("--out", default="runs/probe")
    parser.add_argument("--log", default="runs/probe/probe.jsonl")
    parser.add_argument("--plot", default=None, help="comma-separated logs to plot instead of training")
    parser.add_argument("--figure", default="docs/images/scaling-probe.png")
    parser.add_argument("--reference", type=float, default=None, help="built-in model's x0_band (for --plot)")
    parser.add_argument("--goal", default=None, help="LO,HI: the x0_band range a goal would need; --plot shades it and "
                                                      "prints each fit's CPU-minutes to reach it")
    parser.add_argument("--reference-model", default=None, help="print this model's x0_band and exit")
    args = parser.parse_args()
    if args.reference_model:
        reference(args)
    elif args.plot:
        plot(args)
    else:
        run(args)


if __name__ == "__main__":
    main()
