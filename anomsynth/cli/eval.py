"""``python -m anomsynth eval --dataset world|rugd|rellis --root DIR -o OUTDIR``: Table I on a dataset.

Computes each method's anomaly map for N evaluation images (cached per image: run it again to
resume), then the class-frequency-weighted pixel AUC-PR (average precision and trapezoid), best
pixel F1 and SegmentMeIfYouCan's full set (AUROC, FPR95; per component sIoU, PPV, F1 at sIoU
0.25 / 0.5 / 0.75 and F1*, under SMIYC's and the paper's size rules), weighted and unweighted, each
with a 95% bootstrap interval over images; the figures at the model's calibrated thresholds (1 % and
5 % ID pixel false-positive rate) with the measured ID rate; `ours` minus every other method
(paired bootstrap); which stage failed on each component `ours` misses. Writes OUTDIR/table.md,
results.json, pr_curves.png and failures/. Without --methods: the paper's method and every
baseline / ablation that runs offline.
"""

from __future__ import annotations

import argparse

from anomsynth.errors import AnomsynthError

# the EditConfig fields eval takes as options (guidance comes with each method; seed is eval's own)
EDIT_OPTIONS = ("strength", "sampler", "steps", "t_start", "eta", "evaluate_at", "robust_scale")


def _rates(text: str) -> tuple[float, ...]:
    """``"0.01,0.05"`` -> ``(0.01, 0.05)``."""
    try:
        return tuple(float(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"--fpr takes rates like 0.01,0.05, got {text!r}") from None


def add_parser(subparsers) -> None:
    from anomsynth.cli.common import add_device_arg, add_settings_args
    from anomsynth.eval.config import METRIC_VARIANTS
    from anomsynth.eval.methods import BUILTIN, DEFAULT_METHODS
    from anomsynth.eval.metrics import DEFAULT_BINS

    p = subparsers.add_parser("eval", help="evaluate methods and baselines (Table I)", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", required=True, choices=("world", "rugd", "rellis"))
    p.add_argument("--root", required=True, help="dataset folder")
    p.add_argument("-o", "--out", required=True, metavar="OUTDIR", help="output (and cache) folder")
    p.add_argument("--methods", default=None,
                   help=f"comma-separated, NAME or NAME[key=value,...]; known: {', '.join(BUILTIN)} "
                        f"(default: {','.join(DEFAULT_METHODS)})")
    p.add_argument("--n", type=int, default=None, help="evaluate N images spread evenly over the list (default all)")
    p.add_argument("--subset", choices=("ood", "all", "id"), default="ood",
                   help="ood: images with anomalies (default); all: also the ID test images; id (world): only "
                        "the ID test images (their false-positive rate at the calibrated thresholds)")
    p.add_argument("--split", default=None,
                   help="RUGD: all (default), train, val or test scenes; RELLIS-3D: test (default), val, train")
    p.add_argument("--include-water", action="store_true", help="RUGD: count water as OOD (paper's appendix)")
    p.add_argument("--model", default="default", help="diffusion model: 'default' or a model folder / checkpoint")
    add_device_arg(p)
    add_settings_args(p, "synthesis (base settings of 'ours'; methods override what they change; defaults: detect's)",
                      names=EDIT_OPTIONS)
    p.add_argument("--seed", type=int, default=0, help="image i of the list is edited with seed + i")
    i = p.add_argument_group("instruments (rows added to the table)")
    i.add_argument("--samples", type=int, default=0, metavar="N",
                   help="add ours[samples=N]: the mean map of N seeds (image i: seeds seed+i ... seed+i+N-1), "
                        "compared with ours' own setting (paired bootstrap); 0: no such row")
    i.add_argument("--anytime", type=int, default=0, metavar="K",
                   help="add ours[anytime=k/K], k < K: the map from mu0(x_t) after k/K of the reverse steps; "
                        "AUC-PR against the steps in results.json, table.md and anytime.png")
    m = p.add_argument_group("metrics")
    m.add_argument("--bins", type=int, default=DEFAULT_BINS, help="score bins of the streaming histograms")
    m.add_argument("--fpr", type=_rates, default=(0.01, 0.05), metavar="F[,F...]",
                   help="the calibrated-threshold figures use the model's thresholds at these pixel false-positive "
                        "rates on its ID calibration images (default 0.01,0.05)")
    m.add_argument("--min-pred-size", type=int, default=None,
                   help="F1* (SMIYC rules): discard predicted components below this many pixels (default: SMIYC's "
                        "500 px at 2048x1024 scaled to the image area, at least 4)")
    m.add_argument("--min-gt-size", type=int, default=None,
                   help="F1* (SMIYC rules): ignore GT components below this many pixels (default: 100 px scaled, "
                        "at least 4)")
    m.add_argument("--metric-variant", choices=METRIC_VARIANTS, default="ours",
                   help="ours (default); authors: also the authors' own AUC-PR and segment F1 (their public code)")
    m.add_argument("--bootstrap", type=int, default=1000, help="bootstrap resamples over images (0 = no intervals)")
    m.add_argument("--bootstrap-seed", type=int, default=0)
    m.add_argument("--no-attribution", action="store_true", help="skip the failure attribution of 'ours'")
    m.add_argument("--weight-frames", type=int, default=2000,
                   help="training frames read for the class frequencies (evenly spaced; 0 = all)")
    b = p.add_argument_group("baselines")
    b.add_argument("--fit-images", type=int, default=200, help="training images whose features fit the baselines")
    b.add_argument("--fit-samples", type=int, default=50_000, help="training feature vectors kept (NN: 50,000)")
    s = p.add_argument_group("scale-out")
    s.add_argument("--workers", type=int, default=1, help="Ray workers (1: in this process, no Ray)")
    s.add_argument("--ray-address", default=None, help="join a running Ray cluster (e.g. auto or HOST:PORT)")
    s.add_argument("--gpus-per-worker", type=float, default=0.0)
    s.add_argument("--threads-per-worker", type=int, default=None, help="torch threads per Ray worker")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads of this process")
    p.add_argument("--no-plots", action="store_true")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from anomsynth.cli.common import settings_from_args
    from anomsynth.devices import resolve_device
    from anomsynth.diffusion.edit_config import EditConfig
    from anomsynth.eval.config import EvalConfig
    from anomsynth.eval.runner import run as run_eval

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.n is not None and args.n < 1:
        raise AnomsynthError("--n must be at least 1")
    edit = EditConfig(**settings_from_args(args, EDIT_OPTIONS), seed=args.seed)
    edit.validate()
    config = EvalConfig(
        dataset=args.dataset, root=args.root, out=args.out, methods=args.methods, n=args.n, subset=args.subset,
        split=args.split, include_water=args.include_water, model=args.model, device=str(resolve_device(args.device)),
        edit=edit,
        seed=args.seed, bins=args.bins, min_pred_size=args.min_pred_size, min_gt_size=args.min_gt_size,
        metric_variant=args.metric_variant, calibrated_fprs=args.fpr, bootstrap=args.bootstrap,
        bootstrap_seed=args.bootstrap_seed,
        attribution=not args.no_attribution, samples=args.samples, anytime=args.anytime,
        weight_frames=args.weight_frames or None, fit_images=args.fit_images, fit_samples=args.fit_samples,
        workers=args.workers, ray_address=args.ray_address, gpus_per_worker=args.gpus_per_worker,
        threads_per_worker=args.threads_per_worker, plots=not args.no_plots)
    results = run_eval(config)
    from anomsynth.eval.report import markdown_table

    print(markdown_table(results))
    print(f"{results['images_computed']} images computed in {results['wall_seconds']:.1f} s -> {args.out}")
    return 0
