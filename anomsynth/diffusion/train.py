"""Training a DDPM on a folder of in-distribution images.

The loop is deliberately plain: images preloaded at the model's resolution, one seeded
``torch.Generator`` for batches and noise, AdamW, an EMA of the weights, v/epsilon/x0 targets.
A checkpoint (safetensors tensors + JSON scalars, no pickle) holds everything the loop's state
depends on, so an interrupted run resumes to exactly the result of an uninterrupted one.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from anomsynth.data.training_images import find_images, load_training_images
from anomsynth.devices import AUTO, resolve_device
from anomsynth.diffusion.denoiser import Denoiser
from anomsynth.diffusion.loaders import build_network, load_model, save_model
from anomsynth.diffusion.noise_schedule import NoiseSchedule, alpha_bar_at, q_sample, v_from_eps_x0
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import to_model_range

LOSS_WEIGHTINGS = ("uniform", "min-snr")
LR_SCHEDULES = ("constant", "cosine")


@dataclass
class TrainConfig:
    """Everything a training run depends on (saved with every checkpoint)."""

    image_size: tuple[int, int] = (64, 80)
    channels: tuple[int, ...] = (32, 64, 128, 128)
    attention_levels: tuple[bool, ...] = (False, False, False, True)
    layers_per_block: int = 1
    prediction: str = "v"
    schedule: str = "cosine"
    timesteps: int = 1000
    batch_size: int = 16
    lr: float = 3e-4
    warmup_steps: int = 200
    ema_decay: float = 0.999
    steps: int = 10_000
    seed: int = 0
    hflip: bool = True
    loss_weighting: str = "uniform"  # "uniform" or "min-snr" (Hang et al. 2023, min(SNR, gamma))
    min_snr_gamma: float = 5.0
    lr_schedule: str = "constant"  # after warm-up: "constant" or "cosine" (down to lr_min)
    lr_min: float = 1e-5
    init_from: str | None = None  # warm start: an exported model folder (weights only)

    def __post_init__(self):
        self.image_size = tuple(self.image_size)
        self.channels = tuple(self.channels)
        self.attention_levels = tuple(self.attention_levels)
        if self.loss_weighting not in LOSS_WEIGHTINGS:
            raise AnomsynthError(f"loss_weighting must be one of {', '.join(LOSS_WEIGHTINGS)}, "
                                 f"got {self.loss_weighting!r}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise AnomsynthError(f"lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got {self.lr_schedule!r}")
        if len(self.attention_levels) != len(self.channels):
            raise AnomsynthError("attention_levels needs one entry per channel level")
        factor = 2 ** (len(self.channels) - 1)
        if self.image_size[0] % factor or self.image_size[1] % factor:
            raise AnomsynthError(f"image size {self.image_size} must be divisible by {factor} "
                                 f"for {len(self.channels)} levels")


def unet_spec(config: TrainConfig) -> dict:
    """The diffusers UNet2DModel network spec of a training config (attention only where asked)."""
    down = ["AttnDownBlock2D" if a else "DownBlock2D" for a in config.attention_levels]
    up = ["AttnUpBlock2D" if a else "UpBlock2D" for a in reversed(config.attention_levels)]
    return {
        "type": "diffusers.UNet2DModel",
        "config": {
            "sample_size": list(config.image_size),
            "in_channels": 3,
            "out_channels": 3,
            "block_out_channels": list(config.channels),
            "layers_per_block": config.layers_per_block,
            "down_block_types": down,
            "up_block_types": up,
            "norm_num_groups": 16,
            "attention_head_dim": 32,
        },
    }


def new_denoiser(config: TrainConfig) -> Denoiser:
    spec = unet_spec(config)
    torch.manual_seed(config.seed)
    network, _ = build_network(spec)
    schedule = NoiseSchedule.named(config.schedule, config.timesteps)
    return Denoiser(network, schedule, config.prediction, config.image_size, True, spec)


def training_target(prediction: str, x0: torch.Tensor, eps: torch.Tensor, alpha_bar: torch.Tensor) -> torch.Tensor:
    """The regression target of the loss for each prediction type."""
    if prediction == "epsilon":
        return eps
    if prediction == "v":
        return v_from_eps_x0(eps, x0, alpha_bar)
    return x0


def learning_rate(config: TrainConfig, step: int) -> float:
    """Linear warm-up, then constant, or a cosine decay to ``lr_min`` at ``config.steps``."""
    warm = min(1.0, (step + 1) / max(1, config.warmup_steps))
    if config.lr_schedule == "constant" or step < config.warmup_steps:
        return config.lr * warm
    progress = min(1.0, (step - config.warmup_steps) / max(1, config.steps - config.warmup_steps))
    return config.lr_min + 0.5 * (config.lr - config.lr_min) * (1.0 + math.cos(math.pi * progress))


def loss_weights(config: TrainConfig, alpha_bar: torch.Tensor) -> torch.Tensor:
    """(B,) per-sample loss weights. min-SNR-gamma: min(SNR, gamma) / w0, with w0 = SNR + 1 for
    v, SNR for epsilon and 1 for x0 targets (the weight that turns each loss into the x0 loss)."""
    if config.loss_weighting == "uniform":
        return torch.ones_like(alpha_bar)
    snr = alpha_bar / (1.0 - alpha_bar)
    clipped = snr.clamp(max=config.min_snr_gamma)
    base = {"v": snr + 1.0, "epsilon": snr, "x0": torch.ones_like(snr)}[config.prediction]
    return clipped / base


class Trainer:
    """Owns the model, its EMA, the optimiser and the RNG; ``run`` trains to ``config.steps``."""

    def __init__(self, config: TrainConfig, images: torch.Tensor, run_dir: str | Path, device: str = AUTO,
                 channels_last: bool = False, compile: bool = False):
        """``channels_last`` and ``compile`` (torch.compile of the training forward) change speed only,
        not the run's result beyond float rounding, so they are not part of ``config``."""
        self.config = config
        self.images = images
        self.run_dir = Path(run_dir)
        self.device = resolve_device(device)  # auto: the first CUDA GPU, else the CPU
        self.memory_format = torch.channels_last if channels_last else torch.contiguous_format
        self.model = new_denoiser(config).to(self.device, memory_format=self.memory_format).train()
        self.forward = torch.compile(self.model) if compile else self.model
        self.ema = new_denoiser(config).to(self.device).eval().requires_grad_(False)
        if config.init_from:
            self.model.network.load_state_dict(load_model(config.init_from).network.state_dict())
        self.ema.load_state_dict(self.model.state_dict())
        self.optimizer = torch.optim.AdamW(self.model.network.parameters(), lr=config.lr, weight_decay=0.0)
        self.generator = torch.Generator().manual_seed(config.seed)
        self.step = 0
        self.elapsed = 0.0
        self.last_loss = math.nan

    # -- one step ------------------------------------------------------------------------------
    def sample_batch(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(x0 (B,3,H,W) in [-1,1], eps, index (B,)) drawn from the run's generator (CPU)."""
        g, c = self.generator, self.config
        idx = torch.randint(0, len(self.images), (c.batch_size,), generator=g)
        x0 = to_model_range(self.images[idx].float() / 255.0)
        if c.hflip:
            flip = torch.rand(c.batch_size, generator=g) < 0.5
            x0 = torch.where(flip[:, None, None, None], x0.flip(-1), x0)
        eps = torch.randn(x0.shape, generator=g)
        index = torch.randint(0, c.timesteps, (c.batch_size,), generator=g)
        return x0, eps, index

    def train_step(self) -> float:
        x0, eps, index = (t.to(self.device) for t in self.sample_batch())
        alpha_bar = alpha_bar_at(self.model.schedule, index.cpu()).to(self.device)
        x_t = q_sample(x0, eps, alpha_bar).contiguous(memory_format=self.memory_format)
        target = training_target(self.config.prediction, x0, eps, alpha_bar)
        per_sample = F.mse_loss(self.forward(x_t, index), target, reduction="none").flatten(1).mean(1)
        loss = (loss_weights(self.config, alpha_bar.flatten().float()) * per_sample).mean()
        for group in self.optimizer.param_groups:
            group["lr"] = learning_rate(self.config, self.step)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.network.parameters(), 1.0)
        self.optimizer.step()
        decay = min(self.config.ema_decay, (1 + self.step) / (10 + self.step))
        with torch.no_grad():
            torch._foreach_lerp_(list(self.ema.parameters()), list(self.model.parameters()), 1.0 - decay)
        self.step += 1
        return float(loss.detach())

    # -- the loop ------------------------------------------------------------------------------
    def run(self, save_every: int = 1000, sample_every: int = 0, max_minutes: float | None = None,
            progress: bool = True) -> dict:
        """Train until ``config.steps`` (or ``max_minutes``); checkpoints and the log go to run_dir."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        log = (self.run_dir / "log.jsonl").open("a")
        started = time.time() - self.elapsed
        bar = tqdm(total=self.config.steps, initial=self.step, desc="training", disable=not progress,
                   dynamic_ncols=True)
        stopped_early = False
        try:
            while self.step < self.config.steps:
                self.last_loss = self.train_step()
                self.elapsed = time.time() - started
                bar.update(1)
                bar.set_postfix(loss=f"{self.last_loss:.4f}")
                if self.step % 50 == 0:
                    row = {"step": self.step, "loss": self.last_loss, "elapsed_s": round(self.elapsed, 1)}
                    log.write(json.dumps(row) + "\n")
                    log.flush()
                if save_every and self.step % save_every == 0:
                    self.save_checkpoint()
                    self.export(self.run_dir / "model", {"training": {"step": self.step, "loss": self.last_loss}})
                if sample_every and self.step % sample_every == 0:
                    self.save_samples(self.run_dir / f"samples-{self.step:06d}.png")
                if max_minutes is not None and self.elapsed > 60 * max_minutes:
                    stopped_early = True
                    break
        finally:
            bar.close()
            log.close()
        self.save_checkpoint()
        return {"step": self.step, "elapsed_s": self.elapsed, "loss": self.last_loss, "stopped_early": stopped_early}

    def save_samples(self, path: Path, n: int = 16, steps: int = 50) -> Path:
        from torchvision.utils import save_image as save_grid

        from anomsynth.diffusion.sampler import sample_unguided

        images = sample_unguided(self.ema, n, steps=steps, seed=1234)
        save_grid(images, str(path), nrow=int(math.ceil(math.sqrt(n))), padding=2, pad_value=1.0)
        return path

    # -- checkpoints (safetensors + JSON, no pickle) --------------------------------------------
    def checkpoint_paths(self) -> tuple[Path, Path]:
        return self.run_dir / "checkpoint.safetensors", self.run_dir / "checkpoint.json"

    def save_checkpoint(self) -> None:
        from safetensors.torch import save_file

        tensors = {f"model.{k}": v for k, v in self.model.network.state_dict().items()}
        tensors.update({f"ema.{k}": v for k, v in self.ema.network.state_dict().items()})
        opt = self.optimizer.state_dict()
        for pid, state in opt["state"].items():
            for key, value in state.items():
                tensors[f"opt.{pid}.{key}"] = torch.as_tensor(value)
        tensors["rng"] = self.generator.get_state()
        tensors = {k: v.detach().cpu().contiguous() for k, v in tensors.items()}
        weights, meta = self.checkpoint_paths()
        weights.parent.mkdir(parents=True, exist_ok=True)
        save_file(tensors, str(weights) + ".tmp")
        Path(str(weights) + ".tmp").replace(weights)
        meta.write_text(json.dumps({
            "step": self.step, "elapsed_s": self.elapsed, "loss": self.last_loss,
            "config": asdict(self.config), "param_groups": opt["param_groups"],
        }, indent=1))

    def load_checkpoint(self) -> bool:
        """Resume from run_dir's checkpoint if there is one; True if resumed."""
        from safetensors.torch import load_file

        weights, meta = self.checkpoint_paths()
        if not weights.is_file() or not meta.is_file():
            return False
        info = json.loads(meta.read_text())
        stored, wanted = asdict(TrainConfig(**info["config"])), asdict(self.config)
        stored.pop("steps"), wanted.pop("steps")  # a run may be extended to more steps
        if stored != wanted:
            changed = ", ".join(k for k in wanted if stored.get(k) != wanted[k])
            raise AnomsynthError(f"{meta} was made with other settings ({changed}); "
                                 "use a new run folder or the same settings")
        tensors = load_file(str(weights))
        self.model.network.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
        self.ema.network.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("ema.")})
        state: dict = {}
        for key, value in tensors.items():
            if key.startswith("opt."):
                _, pid, name = key.split(".", 2)
                state.setdefault(int(pid), {})[name] = value.to(self.device) if name != "step" else value
        self.optimizer.load_state_dict({"state": state, "param_groups": info["param_groups"]})
        self.generator.set_state(tensors["rng"])
        self.step, self.elapsed, self.last_loss = info["step"], info["elapsed_s"], info["loss"]
        return True

    def export(self, directory: str | Path, extra: dict | None = None) -> Path:
        """Save the EMA model in anomsynth's format (model.json + model.safetensors)."""
        return save_model(self.ema, directory, extra)


def train(data_dir, run_dir, config: TrainConfig, device: str = AUTO, save_every: int = 1000,
          sample_every: int = 0, max_minutes: float | None = None, progress: bool = True,
          channels_last: bool = False, compile: bool = False) -> dict:
    """Train (or resume) a run on the images under ``data_dir``; exports ``run_dir/model``.
    ``channels_last`` / ``compile``: speed options of :class:`Trainer` (same result up to rounding)."""
    files = find_images(data_dir)
    images = load_training_images(files, config.image_size, progress)
    trainer = Trainer(config, images, run_dir, device, channels_last=channels_last, compile=compile)
    resumed = trainer.load_checkpoint()
    summary = trainer.run(save_every, sample_every, max_minutes, progress)
    summary.update({"resumed": resumed, "images": len(files), "data_dir": str(data_dir)})
    export_dir = trainer.export(Path(run_dir) / "model", {"training": {**summary, "config": asdict(config)}})
    trainer.save_samples(Path(run_dir) / "samples-final.png")
    summary["model_dir"] = str(export_dir)
    return summary
