"""Feature upsampling to the input's resolution: ``bilinear``, ``bilateral`` or ``jbu``.

* ``bilateral``: a *parameter-free* joint bilateral filter stack (Kopf et al. 2007's joint
  bilateral upsampling with fixed Gaussian kernels). It is not FeatUp: nothing is learned.
* ``jbu``: FeatUp's learned JBU (Fu et al., ICLR 2024), only with its trained weights loaded by
  path (:func:`load_featup_jbu`); FeatUp's stage layout: every stage doubles the resolution
  (4 stages, 14 -> 224 for CLIP at 224 px); the result is then resized to the target size.

Both are stacks of stages. A stage upsamples the features bicubically to the stage size and then filters them with
a kernel over a ``(2r+1)^2`` window that is a spatial Gaussian times a *range* kernel computed on
the guidance image (average-pooled to the stage size), so features do not leak across image edges.

Range kernel (per pixel p, neighbour q, softmax over the window):
    parameter-free:  softmax_q( -||g_p - g_q||^2 / (2 sigma_range^2) )     (a Gaussian range kernel)
    learned (FeatUp): softmax_q( exp(range_temp) * <k_p, k_q> ),  k = range_proj(g)
Spatial kernel: exp(-||d||^2 / (2 sigma_spatial^2)), d the offset in units of the radius
(so d in [-1, 1]^2, as in FeatUp). Kernel = range * spatial, normalised over the window; a learned
stage adds ``0.1 * fixup_proj([kernel, g])``. A learned stack ends with
``x + 0.1 * fixup_proj(x)``. Parameter names and shapes match FeatUp's ``JBUStack`` so its released
state dicts load strictly (:func:`jbu_from_featup_state_dict`).

Memory: the window is applied with shifted multiply-adds over the ``(2r+1)^2`` offsets, never an
unfold of ``(H*W, C, k^2)``; the largest buffer besides the features is the ``(B, k^2, H, W)``
kernel. All plain PyTorch; runs on CPU.
"""

from __future__ import annotations

import math
from collections import OrderedDict

import torch
import torch.nn as nn
import torch.nn.functional as F

from anomsynth.errors import AnomsynthError


def bilinear(features: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """``(B, C, h, w)`` -> ``(B, C, H, W)``, bilinear, ``align_corners=False``."""
    if tuple(features.shape[-2:]) == tuple(size):
        return features
    return F.interpolate(features, size=tuple(size), mode="bilinear", align_corners=False)


def stage_sizes(source: tuple[int, int], target: tuple[int, int], n_stages: int | None = None,
                max_factor: float = 2.0) -> list[tuple[int, int]]:
    """Sizes after each stage from ``source`` (h, w) to ``target`` (H, W): a geometric progression,
    ``n_stages`` of them, or as few as keep every stage's factor <= ``max_factor``."""
    ratio = max(target[0] / source[0], target[1] / source[1])
    if n_stages is None:
        n_stages = max(1, math.ceil(math.log(max(ratio, 1.0)) / math.log(max_factor) - 1e-9))
    sizes = []
    for i in range(1, n_stages + 1):
        f = i / n_stages
        sizes.append((max(1, round(source[0] * (target[0] / source[0]) ** f)),
                      max(1, round(source[1] * (target[1] / source[1]) ** f))))
    sizes[-1] = tuple(target)
    return sizes


def spatial_kernel(radius: int, sigma: torch.Tensor | float) -> torch.Tensor:
    """``(k*k,)`` Gaussian weights over the window offsets (row-major), offsets scaled to [-1, 1]."""
    sigma = torch.as_tensor(sigma, dtype=torch.float32)
    d = torch.linspace(-1, 1, 2 * radius + 1, device=sigma.device)
    dy, dx = torch.meshgrid(d, d, indexing="ij")
    return torch.exp(-(dy.square() + dx.square()).reshape(-1) / (2 * sigma ** 2))


def _pad(x: torch.Tensor, r: int) -> torch.Tensor:
    mode = "reflect" if min(x.shape[-2:]) > r else "replicate"
    return F.pad(x, [r] * 4, mode=mode)


def window_logits(keys: torch.Tensor, radius: int, kind: str) -> torch.Tensor:
    """Range-kernel logits ``(B, k*k, H, W)`` for keys ``(B, D, H, W)`` (shifted, no unfold).

    ``kind="distance"``: ``-||k_p - k_q||^2``; ``kind="dot"``: ``<k_p, k_q>``.
    """
    _, _, h, w = keys.shape
    padded = _pad(keys, radius)
    d = 2 * radius + 1
    out = keys.new_empty(keys.shape[0], d * d, h, w)
    for i in range(d):
        for j in range(d):
            shifted = padded[:, :, i:i + h, j:j + w]
            if kind == "dot":
                out[:, i * d + j] = (shifted * keys).sum(1)
            else:
                out[:, i * d + j] = -(shifted - keys).square().sum(1)
    return out


def apply_window(features: torch.Tensor, kernel: torch.Tensor, radius: int) -> torch.Tensor:
    """``sum_q kernel[:, q] * features shifted by q``: ``(B, C, H, W)``, ``(B, k*k, H, W)`` -> ``(B, C, H, W)``."""
    _, _, h, w = features.shape
    padded = _pad(features, radius)
    d = 2 * radius + 1
    out = torch.zeros_like(features)
    for i in range(d):
        for j in range(d):
            out.addcmul_(padded[:, :, i:i + h, j:j + w], kernel[:, i * d + j:i * d + j + 1])
    return out


class JBUStage(nn.Module):
    """One joint bilateral upsampling stage: ``(B, C, h, w)`` + guide ``(B, 3, H', W')`` -> ``(B, C, H', W')``.

    ``learned=False``: parameter-free (``sigma_spatial``, ``sigma_range`` as buffers).
    ``learned=True``: FeatUp's ``JBULearnedRange`` parameters: ``range_temp`` (), ``range_proj``
    (Conv 3->key_dim, GELU, Dropout, Conv key_dim->key_dim), ``fixup_proj`` (Conv 3+k^2 -> k^2,
    GELU, Dropout, Conv k^2 -> k^2, input order [kernel, guide]), ``sigma_spatial`` ().
    """

    def __init__(self, radius: int = 3, sigma_spatial: float = 1.0, sigma_range: float = 0.1,
                 learned: bool = False, key_dim: int = 32, guidance_dim: int = 3):
        super().__init__()
        self.radius, self.learned = radius, learned
        k2 = (2 * radius + 1) ** 2
        if learned:
            self.range_temp = nn.Parameter(torch.tensor(0.0))
            self.range_proj = nn.Sequential(OrderedDict([
                ("0", nn.Conv2d(guidance_dim, key_dim, 1)), ("1", nn.GELU()),
                ("2", nn.Dropout2d(0.1)), ("3", nn.Conv2d(key_dim, key_dim, 1))]))
            self.fixup_proj = nn.Sequential(OrderedDict([
                ("0", nn.Conv2d(guidance_dim + k2, k2, 1)), ("1", nn.GELU()),
                ("2", nn.Dropout2d(0.1)), ("3", nn.Conv2d(k2, k2, 1))]))
            self.sigma_spatial = nn.Parameter(torch.tensor(float(sigma_spatial)))
        else:
            self.register_buffer("sigma_spatial", torch.tensor(float(sigma_spatial)), persistent=False)
            self.register_buffer("sigma_range", torch.tensor(float(sigma_range)), persistent=False)

    def kernel(self, guide: torch.Tensor) -> torch.Tensor:
        """Normalised window weights ``(B, k*k, H, W)`` for a guide ``(B, 3, H, W)``."""
        if self.learned:
            keys = self.range_proj(guide)
            temp = self.range_temp.exp().clamp(1e-4, 1e4)
            logits = temp * window_logits(keys, self.radius, "dot")
        else:
            logits = window_logits(guide, self.radius, "distance") / (2 * self.sigma_range ** 2)
        weights = torch.softmax(logits, dim=1) * spatial_kernel(self.radius, self.sigma_spatial).to(guide).view(
            1, -1, 1, 1
        )
        weights = weights / weights.sum(1, keepdim=True).clamp_min(1e-7)
        if self.learned:
            weights = weights + 0.1 * self.fixup_proj(torch.cat([weights, guide], dim=1))
        return weights

    def forward(self, features: torch.Tensor, guide: torch.Tensor,
                kernel: torch.Tensor | None = None) -> torch.Tensor:
        """``kernel`` (from :meth:`kernel`, batch 1 or B) may be passed to reuse it across calls."""
        size = tuple(guide.shape[-2:])
        up = F.interpolate(features, size=size, mode="bicubic", align_corners=False)
        return apply_window(up, self.kernel(guide) if kernel is None else kernel, self.radius)


class JBUStack(nn.Module):
    """Stacked JBU stages: features ``(B, C, h, w)``, guide ``(B, 3, H, W)`` in [0, 1] -> ``(B, C, H, W)``.

    Parameter-free by default (the ``bilateral`` upsampler: as many stages as keep each factor
    <= 2; radius 3, sigma_spatial 1 (= radius/1 in window units, i.e. 3 px), sigma_range 0.1 in
    RGB). ``learned=True, feat_dim=C`` builds FeatUp's 4-stage ``JBUStack`` layout (``up1``..``up4``,
    ``fixup_proj.1``) so its state dict loads strictly; as in FeatUp every learned stage doubles
    the resolution (16x in all), and the result is resized bilinearly to the guide's size.
    """

    def __init__(self, radius: int = 3, sigma_spatial: float = 1.0, sigma_range: float = 0.1,
                 learned: bool = False, feat_dim: int | None = None, n_stages: int = 4, key_dim: int = 32):
        super().__init__()
        self.learned = learned
        self.radius, self.sigma_spatial, self.sigma_range = radius, sigma_spatial, sigma_range
        if learned:
            if feat_dim is None:
                raise ValueError("a learned JBUStack needs feat_dim")
            self.n_stages = n_stages
            for i in range(1, n_stages + 1):
                self.add_module(f"up{i}", JBUStage(radius, sigma_spatial, learned=True, key_dim=key_dim))
            self.fixup_proj = nn.Sequential(OrderedDict([
                ("0", nn.Dropout2d(0.2)), ("1", nn.Conv2d(feat_dim, feat_dim, 1))]))
        else:
            self.n_stages = None
            self.stage = JBUStage(radius, sigma_spatial, sigma_range, learned=False)

    def stages(self, source: tuple[int, int], guide: torch.Tensor):
        """``[(stage module, guide at the stage size, kernel (B_guide, k*k, h', w'))]`` for
        features of size ``source`` and a guide ``(B_guide, 3, H, W)``. The kernels depend only on
        the guide, so one list serves every channel chunk and every image sharing the guide."""
        target = tuple(guide.shape[-2:])
        if self.learned:  # FeatUp: fixed 2x stages
            sizes = [(source[0] * 2 ** i, source[1] * 2 ** i) for i in range(1, self.n_stages + 1)]
        else:
            sizes = stage_sizes(tuple(source), target, self.n_stages)
        out = []
        for i, size in enumerate(sizes):
            stage = getattr(self, f"up{i + 1}") if self.learned else self.stage
            if size == target:
                small_guide = guide
            elif size[0] <= target[0] and size[1] <= target[1]:
                small_guide = F.adaptive_avg_pool2d(guide, size)
            else:
                small_guide = F.interpolate(guide, size=size, mode="bilinear", align_corners=False)
            out.append((stage, small_guide, stage.kernel(small_guide)))
        return out

    def forward(self, features: torch.Tensor, guide: torch.Tensor, stages=None) -> torch.Tensor:
        """``guide`` has batch B or 1 (shared by all feature maps); ``stages`` from :meth:`stages`."""
        if guide.shape[0] not in (1, features.shape[0]):
            raise ValueError(f"features batch {features.shape[0]} != guide batch {guide.shape[0]}")
        stages = stages or self.stages(tuple(features.shape[-2:]), guide.to(features))
        x = features
        for stage, small_guide, kernel in stages:
            x = stage(x, small_guide, kernel)
        if self.learned:
            x = x + 0.1 * self.fixup_proj(x)
        return bilinear(x, tuple(guide.shape[-2:]))


def jbu_from_featup_state_dict(state: dict[str, torch.Tensor]) -> JBUStack:
    """A learned :class:`JBUStack` from a FeatUp JBU-stack state dict (keys ``up1.range_temp`` ...,
    optionally prefixed ``upsampler.`` as in FeatUp's hub checkpoints); loads strictly."""
    prefix = "upsampler." if any(k.startswith("upsampler.") for k in state) else ""
    state = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
    if "fixup_proj.1.weight" not in state or "up1.range_proj.0.weight" not in state:
        raise AnomsynthError("state dict is not a FeatUp JBU stack (no up1.range_proj / fixup_proj.1)")
    feat_dim = state["fixup_proj.1.weight"].shape[0]
    key_dim = state["up1.range_proj.0.weight"].shape[0]
    radius = (math.isqrt(state["up1.fixup_proj.3.weight"].shape[0]) - 1) // 2
    n_stages = len({k.split(".")[0] for k in state if k.startswith("up")})
    stack = JBUStack(radius=radius, learned=True, feat_dim=feat_dim, n_stages=n_stages, key_dim=key_dim)
    stack.load_state_dict(state, strict=True)
    return stack.eval()


def load_featup_jbu(path: str) -> JBUStack:
    """Read a FeatUp JBU checkpoint file (torch ``weights_only`` or safetensors)."""
    from anomsynth.analysis.feature_weights import load_state_dict_file

    return jbu_from_featup_state_dict(load_state_dict_file(str(path)))


def featup_hub_jbu(backbone: str = "maskclip") -> JBUStack:  # pragma: no cover - needs featup + network
    """FeatUp's released JBU for ``backbone`` via torch.hub, run by our CPU implementation.

    Needs the optional ``featup`` package and network access (or a torch.hub cache).
    """
    try:
        import featup  # noqa: F401
    except ImportError:
        raise AnomsynthError("the featup package is not installed; use --upsample jbu or bilinear") from None
    model = torch.hub.load("mhamilton723/FeatUp", backbone, use_norm=False)
    return jbu_from_featup_state_dict(model.upsampler.state_dict())


_DEFAULT_JBU: JBUStack | None = None


UPSAMPLERS = ("bilateral", "bilinear", "jbu")


def upsample(features: torch.Tensor, guide: torch.Tensor, method: str = "bilateral",
             upsampler: nn.Module | None = None) -> torch.Tensor:
    """``features (B, C, h, w)`` -> ``(B, C, H, W)`` at the size of ``guide (B, 3, H, W)``.

    ``method``: ``"bilinear"``, ``"bilateral"`` (the parameter-free :class:`JBUStack`) or ``"jbu"``
    (FeatUp's learned JBU: ``upsampler`` must be given, e.g. from :func:`load_featup_jbu`).
    """
    global _DEFAULT_JBU
    size = tuple(guide.shape[-2:])
    if method == "bilinear":
        return bilinear(features, size)
    if method not in UPSAMPLERS:
        raise AnomsynthError(f"unknown upsample method {method!r}; choose one of {', '.join(UPSAMPLERS)}")
    if method == "jbu" and upsampler is None:
        raise AnomsynthError("upsample 'jbu' is FeatUp's learned JBU: give its weights (--jbu-checkpoint FILE); "
                             "the parameter-free filter is 'bilateral'")
    if tuple(features.shape[-2:]) == size:
        return features
    if upsampler is None:
        _DEFAULT_JBU = _DEFAULT_JBU or JBUStack()
        upsampler = _DEFAULT_JBU
    with torch.inference_mode():
        return upsampler.to(features.device)(features, guide.to(features))
