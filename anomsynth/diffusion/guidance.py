"""Similarity guidance: g = grad_x log r_sim(A, B), r_sim(a, b) = exp(-lam ||a - b||^2).

Optionally robust (``robust_scale = c``, in [-1, 1] units): each pixel's squared difference
r^2 (summed over channels) becomes the Geman-McClure penalty c^2 r^2 / (r^2 + c^2), the same for
r << c and saturating at c^2 for r >> c, so pixels that differ from the input by much more than c
(an anomaly the edit removed) stop being pulled back, while the rest of the scene is held as with
the squared difference. ``None`` is the paper's squared difference.

All images here are in the model's [-1, 1] space, and ``||.||^2`` sums over every value of one
sample (D = C*H*W values). The authors' strength convention is an objective
``-strength * mean((A - B)^2)``, i.e. ``lam = strength / D`` in [-1, 1] units, or
``lam01 = 4 * strength / D`` for images in [0, 1] (:func:`lam_from_strength`).

A guidance mode is data: a name, a function, and whether it needs a differentiable denoiser
call. Each function gets the point ``x`` where the gradient is evaluated, the code index ``i``
of its noise level (-1 = clean), the denoiser, the input ``y`` and ``lam`` (B,), and returns g.

| mode             | A          | B                    | needs d mu0 / d x |
|------------------|------------|----------------------|-------------------|
| reverse (paper)  | mu0(x)     | y                    | yes               |
| reverse-approx   | mu0(x)     | y (grad w.r.t. mu0)  | no                |
| forward          | x          | sqrt(alpha_bar_i) y  | no                |
| mismatched       | x          | y                    | no                |
| ideal (Gaussian) | E over q(x0 | x) of r, closed form | analytic only     |
| none             | -          | -                    | -                 |
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from anomsynth.diffusion.denoiser import Denoiser, Prediction
from anomsynth.diffusion.noise_schedule import alpha_bar_at, broadcast
from anomsynth.errors import AnomsynthError


def lam_from_strength(strength: float, values_per_sample: int) -> float:
    """The authors' scale (objective = -strength * mean squared difference in [-1, 1]) -> lam."""
    return float(strength) / float(values_per_sample)


def strength_from_lam(lam: float, values_per_sample: int) -> float:
    return float(lam) * float(values_per_sample)


def penalty(diff: torch.Tensor, robust_scale: float | None = None) -> torch.Tensor:
    """Per-value penalty of ``diff`` (B, C, H, W): diff^2, or the Geman-McClure penalty of each
    pixel's squared norm spread over its C values (their sum is c^2 r^2 / (r^2 + c^2))."""
    if robust_scale is None:
        return diff ** 2
    c2 = float(robust_scale) ** 2
    r2 = (diff ** 2).sum(dim=1, keepdim=True)
    return diff ** 2 * (c2 / (r2 + c2))


def robust_weight(diff: torch.Tensor, robust_scale: float | None) -> torch.Tensor | float:
    """d penalty / d diff = 2 diff * weight: weight (B, 1, H, W) = (c^2 / (r^2 + c^2))^2, or 1."""
    if robust_scale is None:
        return 1.0
    c2 = float(robust_scale) ** 2
    return (c2 / ((diff ** 2).sum(dim=1, keepdim=True) + c2)) ** 2


def l2_gradient(a: torch.Tensor, b: torch.Tensor, lam: torch.Tensor, robust_scale: float | None = None) -> torch.Tensor:
    """grad_a of -lam sum penalty(a - b) = -2 lam (a - b) [* robust weight]; lam (B,)."""
    diff = a - b
    return -2.0 * broadcast(lam, a) * diff * robust_weight(diff, robust_scale)


def clean_prediction(denoiser: Denoiser, x: torch.Tensor, index: int) -> torch.Tensor:
    """mu0(x) at code index ``index``; at -1 (t = 0) x is already clean."""
    return x if index < 0 else denoiser.predict(x, index).x0


def guide_none(x, index, denoiser, y, lam, prediction=None, robust_scale=None):
    return torch.zeros_like(x)


def guide_mismatched(x, index, denoiser, y, lam, prediction=None, robust_scale=None):
    return l2_gradient(x, y, lam, robust_scale)


def guide_forward(x, index, denoiser, y, lam, prediction=None, robust_scale=None):
    scale = alpha_bar_at(denoiser.schedule, index).sqrt().to(x)
    return l2_gradient(x, scale * y, lam, robust_scale)


def guide_reverse_approx(x, index, denoiser, y, lam, prediction=None, robust_scale=None):
    """The authors' released code: the gradient of the objective w.r.t. mu0, used for x."""
    x0 = prediction.x0 if prediction is not None else clean_prediction(denoiser, x, index)
    return l2_gradient(x0.detach(), y, lam, robust_scale)


def guide_reverse(x, index, denoiser, y, lam, prediction=None, robust_scale=None):
    """The paper: grad_x of -lam ||mu0(x) - y||^2, back-propagated through the denoiser.

    ``prediction`` may carry a mu0 computed from ``x`` with the graph kept (the sampler's own
    forward, when evaluating at x_t); otherwise the denoiser runs here.
    """
    with torch.enable_grad():
        if prediction is not None and prediction.x0.requires_grad:
            x0, source = prediction.x0, x
        else:
            source = x.detach().requires_grad_(True)
            x0 = clean_prediction(denoiser, source, index)
        if not x0.requires_grad:  # index -1: mu0 is the identity
            return l2_gradient(x, y, lam, robust_scale)
        log_r = -(broadcast(lam, x0) * penalty(x0 - y, robust_scale)).sum()
        (grad,) = torch.autograd.grad(log_r, source)
    return grad


def guide_ideal(x, index, denoiser, y, lam, prediction=None, robust_scale=None):
    """Eq. (3) exactly: only the analytic Gaussian denoiser can compute it."""
    ideal = getattr(denoiser.network, "ideal_guidance", None)
    if robust_scale is not None:
        raise AnomsynthError("guidance 'ideal' has a closed form only for the squared difference; unset robust_scale")
    if ideal is None:
        raise AnomsynthError("guidance 'ideal' needs the analytic Gaussian model (only it has a closed form)")
    return ideal(x, index, y, lam)


@dataclass(frozen=True)
class GuidanceMode:
    name: str
    gradient: Callable[..., torch.Tensor]
    needs_graph: bool  # True: the gradient back-propagates through the denoiser
    uses_prediction: bool  # True: it needs mu0 at the evaluation point
    summary: str


GUIDANCE_MODES: dict[str, GuidanceMode] = {
    mode.name: mode
    for mode in (
        GuidanceMode(
            "reverse", guide_reverse, True, True, "reverse timestep matching (the paper): grad through mu0(x_t)"
        ),
        GuidanceMode(
            "reverse-approx",
            guide_reverse_approx,
            False,
            True,
            "reverse matching, gradient w.r.t. mu0 only (authors' code)",
        ),
        GuidanceMode(
            "forward", guide_forward, False, False, "forward timestep matching: x_t vs sqrt(alpha_bar_t) x_input"
        ),
        GuidanceMode("mismatched", guide_mismatched, False, False, "no timestep matching: x_t vs x_input"),
        GuidanceMode("none", guide_none, False, False, "unguided sampling"),
        GuidanceMode("ideal", guide_ideal, False, False, "exact Eq. (3), analytic Gaussian model only"),
    )
}


def get_guidance(name: str) -> GuidanceMode:
    if name not in GUIDANCE_MODES:
        raise AnomsynthError(f"unknown guidance mode {name!r}; choose one of {', '.join(GUIDANCE_MODES)}")
    return GUIDANCE_MODES[name]


def evaluate_guidance(
    mode: GuidanceMode, denoiser: Denoiser, x: torch.Tensor, index: int, y: torch.Tensor, lam: torch.Tensor,
    prediction: Prediction | None = None, robust_scale: float | None = None,
) -> torch.Tensor:
    """g (same shape as x) of ``mode`` at (x, index)."""
    return mode.gradient(x, index, denoiser, y, lam, prediction, robust_scale)


@dataclass(frozen=True)
class Guidance:
    """The guidance hook of one sampling run: ``grad(x, i, prediction)`` -> g (detached).

    ``target`` is the input y (B, ...) in [-1, 1], ``lam`` (B,) the strength in [-1, 1] units,
    ``robust_scale`` the Geman-McClure scale (None: squared difference).
    ``prediction`` may be the step's own denoiser output at (x, i), kept differentiable when
    ``needs_graph`` (the reverse mode then back-propagates through it instead of running the
    denoiser again).
    """

    mode: GuidanceMode
    denoiser: Denoiser
    target: torch.Tensor
    lam: torch.Tensor
    robust_scale: float | None = None

    @property
    def active(self) -> bool:
        return self.mode.name != "none" and bool((self.lam > 0).any())

    @property
    def needs_graph(self) -> bool:
        return self.active and self.mode.needs_graph

    def grad(self, x: torch.Tensor, index: int, prediction: Prediction | None = None) -> torch.Tensor:
        if not self.active:
            return torch.zeros_like(x)
        with torch.set_grad_enabled(self.mode.needs_graph):
            if prediction is None and self.mode.uses_prediction and not self.mode.needs_graph and index >= 0:
                prediction = self.denoiser.predict(x, index)
            g = self.mode.gradient(x, index, self.denoiser, self.target, self.lam, prediction, self.robust_scale)
        return g.detach()
