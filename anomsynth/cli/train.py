"""``python -m anomsynth train DATA_DIR -o RUN_DIR``: train a DDPM on in-distribution images.

DATA_DIR is a folder of images, or a dataset in RUGD's layout (the world's or RUGD's), whose
training scenes' in-distribution frames are used. Running the same command again on the same
RUN_DIR resumes from its last checkpoint, to the same result as an uninterrupted run.
"""

from __future__ import annotations

import argparse
import json

from anomsynth.cli.common import add_device_arg
from anomsynth.devices import resolve_device
from anomsynth.diffusion.train import TrainConfig, train
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import parse_size


def int_list(text: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",")]
    except ValueError:
        raise AnomsynthError(f"expected comma-separated integers, got {text!r}") from None


def add_parser(subparsers) -> None:
    d = TrainConfig()
    parser = subparsers.add_parser("train", help="train a diffusion model on in-distribution images",
                                   description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("data_dir", metavar="DATA_DIR")
    parser.add_argument("-o", "--out", required=True, metavar="RUN_DIR")
    parser.add_argument("--size", default="x".join(map(str, d.image_size)), help="HxW training resolution")
    parser.add_argument("--channels", default=",".join(map(str, d.channels)), help="UNet channels per level")
    parser.add_argument("--attention", default=",".join(str(int(a)) for a in d.attention_levels),
                        help="1 where a level has self-attention (keep it to low resolutions)")
    parser.add_argument("--layers-per-block", type=int, default=d.layers_per_block)
    parser.add_argument("--prediction", default=d.prediction, choices=["v", "epsilon", "x0"])
    parser.add_argument("--schedule", default=d.schedule, choices=["cosine", "linear", "sigmoid"])
    parser.add_argument("--timesteps", type=int, default=d.timesteps)
    parser.add_argument("--steps", type=int, default=d.steps)
    parser.add_argument("--batch-size", type=int, default=d.batch_size)
    parser.add_argument("--lr", type=float, default=d.lr)
    parser.add_argument("--warmup-steps", type=int, default=d.warmup_steps)
    parser.add_argument("--ema-decay", type=float, default=d.ema_decay)
    parser.add_argument("--seed", type=int, default=d.seed)
    parser.add_argument("--loss-weighting", default=d.loss_weighting, choices=["uniform", "min-snr"])
    parser.add_argument("--min-snr-gamma", type=float, default=d.min_snr_gamma)
    parser.add_argument("--lr-schedule", default=d.lr_schedule, choices=["constant", "cosine"])
    parser.add_argument("--lr-min", type=float, default=d.lr_min, help="end of the cosine decay")
    parser.add_argument("--init-from", default=None, metavar="MODEL",
                        help="warm start from an exported model (its weights; its architecture must match)")
    parser.add_argument("--no-hflip", action="store_true", help="no horizontal-flip augmentation")
    parser.add_argument("--save-every", type=int, default=1000, help="checkpoint every N steps")
    parser.add_argument("--sample-every", type=int, default=0, help="sample grid every N steps (0: only at the end)")
    parser.add_argument("--max-minutes", type=float, default=None, help="stop (checkpointed, exported) after this long")
    add_device_arg(parser)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--channels-last", action="store_true",
                        help="channels-last memory format (a speed option; same result up to float rounding)")
    parser.add_argument("--compile", action="store_true",
                        help="torch.compile the training forward (a speed option; compiling takes minutes on CPU)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    channels, attention = int_list(args.channels), int_list(args.attention)
    if args.steps < 1 or args.batch_size < 1:
        raise AnomsynthError("--steps and --batch-size must be at least 1")
    config = TrainConfig(
        image_size=parse_size(args.size), channels=tuple(channels), attention_levels=tuple(bool(a) for a in attention),
        layers_per_block=args.layers_per_block, prediction=args.prediction, schedule=args.schedule,
        timesteps=args.timesteps, batch_size=args.batch_size, lr=args.lr, warmup_steps=args.warmup_steps,
        ema_decay=args.ema_decay, steps=args.steps, seed=args.seed, hflip=not args.no_hflip,
        loss_weighting=args.loss_weighting, min_snr_gamma=args.min_snr_gamma, lr_schedule=args.lr_schedule,
        lr_min=args.lr_min, init_from=args.init_from,
    )
    summary = train(args.data_dir, args.out, config, str(resolve_device(args.device)), args.save_every,
                    args.sample_every, args.max_minutes, channels_last=args.channels_last, compile=args.compile)
    print(json.dumps(summary, indent=2))
    return 0
