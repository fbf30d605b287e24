"""Checkpoints and reference outputs written by denoising-diffusion-pytorch 1.11.0 itself.

The authors trained with (a fork of) 1.11.0, which cannot be installed beside the project's 2.x,
so tests/test_authors_checkpoints.py runs this script in a subprocess with that version first on
the path (installed beside the project, never imported by it):

    pip install --no-deps --target .deps/ddpm-1.11 denoising-diffusion-pytorch==1.11.0
    PYTHONPATH=.deps/ddpm-1.11 python tests/authors_ddpm111.py small OUT.safetensors
    PYTHONPATH=.deps/ddpm-1.11 python tests/authors_ddpm111.py authors OUT_DIR

``small`` writes a small 1.11.0 model (online and EMA GaussianDiffusion states) with its Unet's
output, as one safetensors file (tests/data/ddpm111-small.safetensors was made this way).
``authors`` writes ``OUT_DIR/model-10.pt``, a Trainer checkpoint at the authors' RUGD architecture
with random weights, and ``OUT_DIR/reference.pt``: the library's Unet output, its own DDIM and
DDPM sampling, and one guided step of the authors' sampler, all for stated noise. This script
imports nothing from anomsynth.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from denoising_diffusion_pytorch import GaussianDiffusion, Unet
from denoising_diffusion_pytorch import guided_diffusion as guided
from denoising_diffusion_pytorch.version import __version__
from ema_pytorch import EMA

assert __version__ == "1.11.0", f"run with denoising-diffusion-pytorch 1.11.0 first on the path, not {__version__}"
RUGD_SIZE = (176, 216)  # diffunc/train/rugd_full_id_train.py: image_size = (176, 216)
RELLIS_SIZE = (152, 240)  # diffunc/train/rellis_full_id_train.py


def trainer_state(diffusion: GaussianDiffusion, step: int) -> tuple[dict, GaussianDiffusion]:
    """The dict 1.11.0's Trainer.save writes (denoising_diffusion_pytorch.py lines 986-993), without
    its dataset: the online GaussianDiffusion state, an Adam state, and an EMA built as its Trainer
    builds it (beta 0.995, update every 10), whose weights are moved off the online ones so that
    a loader taking the online weights is caught. -> (checkpoint dict, the EMA GaussianDiffusion)."""
    ema = EMA(diffusion, beta=0.995, update_every=10)
    with torch.no_grad():
        for p in ema.ema_model.parameters():
            p.add_(0.02 * torch.randn_like(p))
    opt = torch.optim.Adam(diffusion.parameters(), lr=8e-5, betas=(0.9, 0.99))
    state = {"step": step, "model": diffusion.state_dict(), "opt": opt.state_dict(), "ema": ema.state_dict(),
             "scaler": None, "version": __version__}
    return state, ema.ema_model.eval()


def small(out: Path) -> None:
    """A small 1.11.0 model and its Unet output, as flat tensors: online.* (GaussianDiffusion
    state), ema.* (the EMA's GaussianDiffusion state), ref.x / ref.t / ref.out / ref.x0."""
    from safetensors.torch import save_file

    torch.manual_seed(0)
    unet = Unet(dim=8, dim_mults=(1, 2), attn_heads=2, attn_dim_head=8)
    diffusion = GaussianDiffusion(unet, image_size=16, timesteps=100)  # defaults: pred_v, sigmoid
    _, ema_model = trainer_state(diffusion, step=1)
    x, t = torch.randn(2, 3, 16, 24), torch.tensor([3, 77])
    with torch.no_grad():
        out_ = ema_model.model(x, t)
        x0 = ema_model.model_predictions(x, t, clip_x_start=False).pred_x_start
    tensors = {f"online.{k}": v for k, v in diffusion.state_dict().items()}
    tensors |= {f"ema.{k}": v for k, v in ema_model.state_dict().items()}
    tensors |= {"ref.x": x, "ref.t": t, "ref.out": out_, "ref.x0": x0}
    save_file({k: v.detach().clone().contiguous() for k, v in tensors.items()}, str(out),
              metadata={"written_by": f"denoising-diffusion-pytorch {__version__}"})


def authors_guided_step(diffusion, x: torch.Tensor, t: int, y: torch.Tensor, guidance_scale: float) -> torch.Tensor:
    """One reverse step t -> t - 1 of the authors' guided sampler with the 'l2_p' conditioner,
    re-implemented from their code (siddancha/anomalies-by-diffusion-synthesis, commit 7188f79, MIT):

    * diffunc/guided_diffusion.py, GaussianDiffusion.p_sample (about lines 185-203): mean, variance
      and log-variance from p_mean_variance(x, t, clip_denoised=True); the mean conditioned; plus
      exp(0.5 log-variance) * randn_like(x) when t > 0;
    * condition_mean (about lines 104-141): t_curr = t - 1; gradient = cond_fn(mean, t_curr);
      new mean = mean + variance * gradient;
    * diffunc/conditioner.py, Conditioner.__call__ with apply_p_transform=True: x_in = p_transform(
      mean, t_curr) = model_predictions(x_in, t_curr, clip_x_start=False).pred_x_start (the mean
      itself at t_curr = -1); log_r = L2Objective.log_r * guidance_scale = -scale * mean over
      (C, H, W) of (x_in - x_targ)^2; the gradient is taken w.r.t. that x_in (the clean estimate).
    """
    b = x.shape[0]
    with torch.no_grad():
        mean, variance, log_variance, _ = diffusion.p_mean_variance(x=x, t=torch.full((b,), t), clip_denoised=True)
    t_curr = t - 1
    with torch.enable_grad():
        x_in = mean.detach().requires_grad_(True)
        if t_curr >= 0:
            x_in = diffusion.model_predictions(x_in, torch.full((b,), t_curr), x_self_cond=False,
                                               clip_x_start=False).pred_x_start
        log_r = guidance_scale * -(x_in - y).square().mean(dim=(1, 2, 3))
        gradient = torch.autograd.grad(log_r.sum(), x_in)[0]
    new_mean = mean.float() + variance * gradient.float()
    noise = torch.randn_like(x) if t > 0 else 0.0
    return new_mean + (0.5 * log_variance).exp() * noise


def authors(out_dir: Path, ddim_steps: int = 3, ddpm_tail: int = 2, guided_t: int = 499,
            guidance_scale: float = 1e5) -> None:
    """model-10.pt at the authors' RUGD architecture and reference.pt (see the module docstring)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    # diffunc/train/rugd_full_id_train.py: Unet(dim=64, dim_mults=(1, 2, 4, 8), flash_attn=True),
    # GaussianDiffusion(image_size=(176, 216), timesteps=1000, sampling_timesteps=250)
    unet = Unet(dim=64, dim_mults=(1, 2, 4, 8), flash_attn=True)
    diffusion = GaussianDiffusion(unet, image_size=RUGD_SIZE, timesteps=1000, sampling_timesteps=250)
    state, ema_model = trainer_state(diffusion, step=10000)
    torch.save(state, str(out_dir / "model-10.pt"))
    ema_model.unnormalize = lambda img: img  # trajectories in the model's [-1, 1] space
    ref = {"ddim_steps": ddim_steps, "ddpm_tail": ddpm_tail, "guided_t": guided_t, "guidance_scale": guidance_scale}
    with torch.no_grad():
        t = torch.tensor([500])
        for name, size in (("rugd", RUGD_SIZE), ("rellis", RELLIS_SIZE)):
            x = torch.randn(1, 3, *size)
            ref[f"x_{name}"], ref[f"out_{name}"] = x, ema_model.model(x, t)
        ref["t"] = t
    shape = (1, 3, *RUGD_SIZE)
    # DDIM, eta 0: 1.11.0's own ddim_sample (lines 689-724), initial noise from torch.manual_seed(1)
    ema_model.sampling_timesteps = ddim_steps
    torch.manual_seed(1)
    ref["ddim"] = ema_model.ddim_sample(shape, return_all_timesteps=True)[0].clone()  # (steps + 1, 3, H, W)
    # DDPM: its own p_sample (lines 661-667) over t = ddpm_tail - 1 .. 0, from q_sample(y, ddpm_tail - 1)
    y = torch.rand(shape, generator=torch.Generator().manual_seed(5)) * 2 - 1
    ref["y"] = y
    torch.manual_seed(2)
    x = ema_model.q_sample(y, torch.tensor([ddpm_tail - 1]), noise=torch.randn(shape))
    trajectory = [x]
    for step in reversed(range(ddpm_tail)):
        x, _ = ema_model.p_sample(x, step)
        trajectory.append(x)
    ref["ddpm"] = torch.cat(trajectory).clone()  # (ddpm_tail + 1, 3, H, W)
    # one guided step of the authors' sampler (scale 1e5: large enough that the guidance moves the
    # step far beyond the test's tolerance); their GaussianDiffusion subclasses 1.11.0's
    # guided_diffusion.GaussianDiffusion with objective 'pred_v' and loads the same state dict
    base = guided.GaussianDiffusion(ema_model.model, image_size=RUGD_SIZE, timesteps=1000, objective="pred_v")
    base.load_state_dict(ema_model.state_dict(), strict=True)
    torch.manual_seed(3)
    x = base.q_sample(y, torch.tensor([guided_t]), noise=torch.randn(shape))
    ref["guided_x"], ref["guided"] = x, authors_guided_step(base, x, guided_t, y, guidance_scale)
    torch.save(ref, str(out_dir / "reference.pt"))


if __name__ == "__main__":
    torch.set_num_threads(int(sys.argv[3]) if len(sys.argv) > 3 else 2)
    {"small": small, "authors": authors}[sys.argv[1]](Path(sys.argv[2]))
