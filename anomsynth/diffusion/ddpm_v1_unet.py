"""The Unet of denoising-diffusion-pytorch 1.x (the authors' library version), in plain torch.

The authors trained their RUGD and RELLIS-3D models with a fork of denoising-diffusion-pytorch
1.11.0 whose Unet tensors are upstream 1.11.0's. That version cannot be installed beside the 2.x
this project depends on, and its blocks are a different function from 2.x's: each ``Block``
normalises with ``GroupNorm(8, C)`` (``norm.weight``, ``norm.bias``) where 2.x uses an RMSNorm
(``norm.g``). This module rebuilds the 1.x network from its structure so that a 1.x state dict
loads with ``strict=True`` under the same names:

* ``init_conv`` 7x7 -> per resolution [ResnetBlock, ResnetBlock, attention, downsample] ->
  ``mid_block1``, ``mid_attn`` (full attention), ``mid_block2`` -> per resolution, reversed,
  [ResnetBlock, ResnetBlock, attention, upsample] with skip concatenations -> ``final_res_block``
  (on the concatenation with the ``init_conv`` output) -> ``final_conv`` 1x1;
* attention is linear (softmax kernels, 4 memory key/values) except at the deepest resolution and
  in the middle, where it is full softmax attention (also with 4 memory key/values);
* time: sinusoidal embedding of the integer step (theta 10000) -> Linear -> GELU -> Linear (4 dim),
  entering each ResnetBlock as a per-channel scale and shift after its first GroupNorm.

Only what the authors use is supported (no self-conditioning, learned variance or learned
sinusoidal embeddings). The network maps ``x (B, C, H, W), t (B,) long -> (B, C, H, W)`` and
needs H and W divisible by ``2 ** (len(dim_mults) - 1)``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from anomsynth.errors import AnomsynthError


class RMSNorm(nn.Module):
    """x / ||x||_channels * g * sqrt(C); g (1, C, 1, 1)."""

    def __init__(self, dim: int):
        super().__init__()
        self.g = nn.Parameter(torch.ones(1, dim, 1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(x, dim=1) * self.g * math.sqrt(x.shape[1])


class SinusoidalPosEmb(nn.Module):
    """(B,) steps -> (B, dim): [sin(t w_k), cos(t w_k)], w_k = theta^(-k / (dim/2 - 1))."""

    def __init__(self, dim: int, theta: float = 10000.0):
        super().__init__()
        self.dim, self.theta = dim, theta

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freqs = torch.exp(torch.arange(half, device=t.device) * -(math.log(self.theta) / (half - 1)))
        angles = t.float()[:, None] * freqs[None, :]
        return torch.cat((angles.sin(), angles.cos()), dim=-1)


class Block(nn.Module):
    """3x3 conv -> GroupNorm -> optional (scale + 1, shift) -> SiLU."""

    def __init__(self, dim: int, dim_out: int, groups: int = 8):
        super().__init__()
        self.proj = nn.Conv2d(dim, dim_out, 3, padding=1)
        self.norm = nn.GroupNorm(groups, dim_out)
        self.act = nn.SiLU()

    def forward(self, x: torch.Tensor, scale_shift=None) -> torch.Tensor:
        x = self.norm(self.proj(x))
        if scale_shift is not None:
            scale, shift = scale_shift
            x = x * (scale + 1) + shift
        return self.act(x)


class ResnetBlock(nn.Module):
    """Two Blocks, the time embedding as scale/shift of the first, plus a (1x1) residual."""

    def __init__(self, dim: int, dim_out: int, time_emb_dim: int, groups: int = 8):
        super().__init__()
        self.mlp = nn.Sequential(nn.SiLU(), nn.Linear(time_emb_dim, dim_out * 2))
        self.block1 = Block(dim, dim_out, groups)
        self.block2 = Block(dim_out, dim_out, groups)
        self.res_conv = nn.Conv2d(dim, dim_out, 1) if dim != dim_out else nn.Identity()

    def forward(self, x: torch.Tensor, time_emb: torch.Tensor) -> torch.Tensor:
        scale_shift = self.mlp(time_emb)[:, :, None, None].chunk(2, dim=1)
        h = self.block2(self.block1(x, scale_shift))
        return h + self.res_conv(x)


def split_heads(qkv: torch.Tensor, heads: int) -> tuple[torch.Tensor, ...]:
    """(B, 3 * heads * d, H, W) -> q, k, v each (B, heads, d, H * W)."""
    b, _, h, w = qkv.shape
    return tuple(part.reshape(b, heads, -1, h * w) for part in qkv.chunk(3, dim=1))


class LinearAttention(nn.Module):
    """Softmax-kernel linear attention with ``num_mem_kv`` learned memory keys/values."""

    def __init__(self, dim: int, heads: int = 4, dim_head: int = 32, num_mem_kv: int = 4):
        super().__init__()
        self.scale, self.heads = dim_head ** -0.5, heads
        hidden = dim_head * heads
        self.norm = RMSNorm(dim)
        self.mem_kv = nn.Parameter(torch.randn(2, heads, dim_head, num_mem_kv))
        self.to_qkv = nn.Conv2d(dim, hidden * 3, 1, bias=False)
        self.to_out = nn.Sequential(nn.Conv2d(hidden, dim, 1), RMSNorm(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, _, h, w = x.shape
        q, k, v = split_heads(self.to_qkv(self.norm(x)), self.heads)  # (B, heads, d, N)
        mem_k, mem_v = (m.expand(b, -1, -1, -1) for m in self.mem_kv)
        k, v = torch.cat((mem_k, k), dim=-1), torch.cat((mem_v, v), dim=-1)
        q = q.softmax(dim=-2) * self.scale
        k = k.softmax(dim=-1)
        context = torch.einsum("bhdn,bhen->bhde", k, v)
        out = torch.einsum("bhde,bhdn->bhen", context, q)
        return self.to_out(out.reshape(b, -1, h, w))


class Attention(nn.Module):
    """Full softmax attention over all positions, with ``num_mem_kv`` memory keys/values."""

    def __init__(self, dim: int, heads: int = 4, dim_head: int = 32, num_mem_kv: int = 4):
        super().__init__()
        self.heads = heads
        hidden = dim_head * heads
        self.norm = RMSNorm(dim)
        self.mem_kv = nn.Parameter(torch.randn(2, heads, num_mem_kv, dim_head))
        self.to_qkv = nn.Conv2d(dim, hidden * 3, 1, bias=False)
        self.to_out = nn.Conv2d(hidden, dim, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, _, h, w = x.shape
        q, k, v = (t.transpose(-1, -2) for t in split_heads(self.to_qkv(self.norm(x)), self.heads))  # (B, heads, N, d)
        mem_k, mem_v = (m.expand(b, -1, -1, -1) for m in self.mem_kv)
        k, v = torch.cat((mem_k, k), dim=-2), torch.cat((mem_v, v), dim=-2)
        out = F.scaled_dot_product_attention(q, k, v)  # softmax(q k^T / sqrt(d)) v
        return self.to_out(out.transpose(-1, -2).reshape(b, -1, h, w))


def downsample(dim: int, dim_out: int) -> nn.Sequential:
    """2x2 space-to-depth (channel c * 4 + 2 * row + col) -> 1x1 conv."""
    return nn.Sequential(nn.PixelUnshuffle(2), nn.Conv2d(dim * 4, dim_out, 1))


def upsample(dim: int, dim_out: int) -> nn.Sequential:
    """Nearest 2x upsampling -> 3x3 conv."""
    return nn.Sequential(nn.Upsample(scale_factor=2, mode="nearest"), nn.Conv2d(dim, dim_out, 3, padding=1))


class UnetV1(nn.Module):
    """denoising-diffusion-pytorch 1.x ``Unet`` (state-dict compatible): ``(x, t) -> output``."""

    def __init__(self, dim: int, dim_mults=(1, 2, 4, 8), channels: int = 3, init_dim: int | None = None,
                 out_dim: int | None = None, resnet_block_groups: int = 8, attn_dim_head: int = 32,
                 attn_heads: int = 4, full_attn=None, flash_attn: bool = False):
        super().__init__()
        del flash_attn  # the same function (and tensors) either way
        self.channels, self.out_dim = channels, out_dim or channels
        init_dim = init_dim or dim
        stages = len(dim_mults)
        full_attn = tuple(full_attn) if full_attn else (False,) * (stages - 1) + (True,)
        if len(full_attn) != stages:
            raise AnomsynthError(f"full_attn needs one entry per dim_mults entry ({stages}), got {len(full_attn)}")
        dims = [init_dim, *(dim * m for m in dim_mults)]
        in_out = list(zip(dims[:-1], dims[1:]))
        time_dim = dim * 4
        self.init_conv = nn.Conv2d(channels, init_dim, 7, padding=3)
        self.time_mlp = nn.Sequential(SinusoidalPosEmb(dim), nn.Linear(dim, time_dim), nn.GELU(),
                                      nn.Linear(time_dim, time_dim))

        def resnet(a, b):
            return ResnetBlock(a, b, time_dim, resnet_block_groups)

        def attention(d, full):
            return (Attention if full else LinearAttention)(d, heads=attn_heads, dim_head=attn_dim_head)

        self.downs, self.ups = nn.ModuleList(), nn.ModuleList()
        for k, ((d_in, d_out), full) in enumerate(zip(in_out, full_attn)):
            last = k == stages - 1
            self.downs.append(nn.ModuleList([
                resnet(d_in, d_in), resnet(d_in, d_in), attention(d_in, full),
                nn.Conv2d(d_in, d_out, 3, padding=1) if last else downsample(d_in, d_out),
            ]))
        mid = dims[-1]
        self.mid_block1 = resnet(mid, mid)
        self.mid_attn = Attention(mid, heads=attn_heads, dim_head=attn_dim_head)
        self.mid_block2 = resnet(mid, mid)
        for k, ((d_in, d_out), full) in enumerate(zip(reversed(in_out), reversed(full_attn))):
            last = k == stages - 1
            self.ups.append(nn.ModuleList([
                resnet(d_out + d_in, d_out), resnet(d_out + d_in, d_out), attention(d_out, full),
                nn.Conv2d(d_out, d_in, 3, padding=1) if last else upsample(d_out, d_in),
            ]))
        self.final_res_block = resnet(dim * 2, dim)
        self.final_conv = nn.Conv2d(dim, self.out_dim, 1)

    @property
    def downsample_factor(self) -> int:
        return 2 ** (len(self.downs) - 1)

    def forward(self, x: torch.Tensor, time: torch.Tensor) -> torch.Tensor:
        if any(size % self.downsample_factor for size in x.shape[-2:]):
            raise AnomsynthError(f"this Unet needs a height and width divisible by {self.downsample_factor}, "
                                 f"got {tuple(x.shape[-2:])}")
        x = self.init_conv(x)
        r = x.clone()
        t = self.time_mlp(time)
        skips = []
        for block1, block2, attn, down in self.downs:
            x = block1(x, t)
            skips.append(x)
            x = block2(x, t)
            x = attn(x) + x
            skips.append(x)
            x = down(x)
        x = self.mid_block1(x, t)
        x = self.mid_attn(x) + x
        x = self.mid_block2(x, t)
        for block1, block2, attn, up in self.ups:
            x = block1(torch.cat((x, skips.pop()), dim=1), t)
            x = block2(torch.cat((x, skips.pop()), dim=1), t)
            x = attn(x) + x
            x = up(x)
        x = self.final_res_block(torch.cat((x, r), dim=1), t)
        return self.final_conv(x)
