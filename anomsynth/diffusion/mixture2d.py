"""A Gaussian mixture prior, where everything guided diffusion needs is closed-form.

Data x0 ~ sum_k w_k N(m_k, S_k) in D dimensions (the teaching world uses D = 2). For
x_t = sqrt(a) x0 + sqrt(1 - a) eps (a = alpha_bar_t):

* the noisy marginal is the mixture sum_k w_k N(sqrt(a) m_k, C_k), C_k = a S_k + (1 - a) I;
* the component posteriors are p(k | x_t) ∝ w_k N(x_t; sqrt(a) m_k, C_k), and given k,
  x0 | x_t ~ N(m_k + G_k (x_t - sqrt(a) m_k), V_k) with the gain G_k = sqrt(a) S_k C_k^-1 and
  V_k = S_k - sqrt(a) G_k S_k; the denoiser E[x0 | x_t] is their posterior-weighted mean;
* with r(x0) = exp(-lam ||x0 - y||^2), a Gaussian integral per component gives
  E[r | x_t, k] = det(I + 2 lam V_k)^(-1/2) exp(-lam (mu_k - y)^T (I + 2 lam V_k)^-1 (mu_k - y)),
  so the ideal guidance g* = grad log E[r | x_t] = sum_k rho_k (s_k + h_k) - sum_k p(k | x_t) s_k,
  with s_k = -C_k^-1 (x_t - sqrt(a) m_k) (the component's score),
  h_k = -2 lam G_k^T (I + 2 lam V_k)^-1 (mu_k - y) and rho_k ∝ p(k | x_t) E[r | x_t, k];
* the guided target p(x0) r(x0) is a mixture again: component k becomes N(m'_k, S'_k) with
  S'_k = (S_k^-1 + 2 lam I)^-1, m'_k = S'_k (S_k^-1 m_k + 2 lam y), and weight
  ∝ w_k det(I + 2 lam S_k)^(-1/2) exp(-lam (m_k - y)^T (I + 2 lam S_k)^-1 (m_k - y)).

One component with a diagonal covariance is the Gaussian model of ``analytic.py`` (tested).
Points are (N, D) tensors; the math runs in float64.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from anomsynth.diffusion.denoiser import Denoiser
from anomsynth.diffusion.noise_schedule import NoiseSchedule
from anomsynth.errors import AnomsynthError


@dataclass(frozen=True)
class GaussianMixture:
    """weights (K,) summing to 1, means (K, D), covs (K, D, D) symmetric positive definite (float64)."""

    weights: torch.Tensor
    means: torch.Tensor
    covs: torch.Tensor

    @classmethod
    def from_components(cls, components) -> GaussianMixture:
        """From ``[{"weight": w, "mean": [..], "cov": [[..], ..]}, ...]``; weights are normalised.
        Anything malformed raises a one-line AnomsynthError."""
        if not isinstance(components, (list, tuple)) or not components:
            raise AnomsynthError("the mixture must be a non-empty list of components "
                                 '[{"weight": w, "mean": [m1, m2], "cov": [[a, b], [b, c]]}, ...]')
        weights, means, covs = [], [], []
        for n, c in enumerate(components, 1):
            if not isinstance(c, dict) or not {"weight", "mean", "cov"} <= set(c):
                raise AnomsynthError(f"component {n} needs the keys weight, mean and cov")
            try:
                weight = float(c["weight"])
                mean = torch.tensor(c["mean"], dtype=torch.float64)
                cov = torch.tensor(c["cov"], dtype=torch.float64)
            except (TypeError, ValueError):
                raise AnomsynthError(f"component {n}: weight, mean and cov must be numbers") from None
            d = mean.numel()
            if mean.ndim != 1 or d == 0 or cov.shape != (d, d):
                raise AnomsynthError(f"component {n}: mean must be a list of D numbers and cov a D x D list "
                                     f"(got mean {list(mean.shape)}, cov {list(cov.shape)})")
            if not (math.isfinite(weight) and weight > 0):
                raise AnomsynthError(f"component {n}: weight must be a positive number, got {c['weight']}")
            if not (torch.isfinite(mean).all() and torch.isfinite(cov).all()):
                raise AnomsynthError(f"component {n}: mean and cov must be finite")
            if not torch.allclose(cov, cov.T, atol=1e-9):
                raise AnomsynthError(f"component {n}: cov must be symmetric, got {cov.tolist()}")
            if float(torch.linalg.eigvalsh(cov).min()) <= 1e-8:
                raise AnomsynthError(f"component {n}: cov must be positive definite, got {cov.tolist()}")
            weights.append(weight)
            means.append(mean)
            covs.append(cov)
        if len({m.numel() for m in means}) > 1:
            raise AnomsynthError("every component must have the same number of dimensions")
        w = torch.tensor(weights, dtype=torch.float64)
        return cls(w / w.sum(), torch.stack(means), torch.stack(covs))

    def to_components(self) -> list[dict]:
        return [{"weight": float(w), "mean": m.tolist(), "cov": c.tolist()}
                for w, m, c in zip(self.weights, self.means, self.covs)]

    @property
    def dims(self) -> int:
        return self.means.shape[1]

    def component_log_pdf(self, x: torch.Tensor) -> torch.Tensor:
        """log w_k + log N(x; m_k, S_k) for x (N, D) -> (N, K)."""
        x = torch.as_tensor(x, dtype=torch.float64)
        normal = torch.distributions.MultivariateNormal(self.means, covariance_matrix=self.covs)
        return self.weights.log() + normal.log_prob(x[:, None, :])

    def log_pdf(self, x: torch.Tensor) -> torch.Tensor:
        """log density (N,) at x (N, D)."""
        return torch.logsumexp(self.component_log_pdf(x), dim=1)

    def responsibilities(self, x: torch.Tensor) -> torch.Tensor:
        """p(k | x) (N, K); their mean over exact samples is ``weights`` (in expectation)."""
        return torch.softmax(self.component_log_pdf(x), dim=1)

    def sample(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """n points (n, D)."""
        k = torch.multinomial(self.weights, n, replacement=True, generator=generator)
        z = torch.randn(n, self.dims, generator=generator, dtype=torch.float64)
        return self.means[k] + torch.einsum("nij,nj->ni", torch.linalg.cholesky(self.covs)[k], z)

    def mean(self) -> torch.Tensor:
        return self.weights @ self.means

    def cov(self) -> torch.Tensor:
        """The mixture's covariance (D, D): within-component plus between-component spread."""
        centred = self.means - self.mean()
        return torch.einsum("k,kij->ij", self.weights, self.covs + centred[:, :, None] * centred[:, None, :])

    def noisy(self, alpha_bar: float) -> GaussianMixture:
        """The marginal of x_t at alpha_bar a: components N(sqrt(a) m_k, a S_k + (1 - a) I)."""
        a = float(alpha_bar)
        eye = torch.eye(self.dims, dtype=torch.float64)
        return GaussianMixture(self.weights, math.sqrt(a) * self.means, a * self.covs + (1 - a) * eye)

    def guided(self, y, lam: float) -> GaussianMixture:
        """The exact guided target p(x0) exp(-lam ||x0 - y||^2), normalised: a mixture again."""
        y = torch.as_tensor(y, dtype=torch.float64).reshape(-1)
        lam = float(lam)
        eye = torch.eye(self.dims, dtype=torch.float64)
        spread = eye + 2 * lam * self.covs  # I + 2 lam S_k
        covs = torch.linalg.solve(spread, self.covs)  # (S^-1 + 2 lam I)^-1 = (I + 2 lam S)^-1 S
        covs = 0.5 * (covs + covs.transpose(1, 2))
        means = torch.einsum("kij,kj->ki", covs, torch.linalg.solve(self.covs, self.means) + 2 * lam * y)
        log_w = self.weights.log() + log_expected_similarity(self.means, spread, y, lam)
        return GaussianMixture(torch.softmax(log_w, dim=0), means, covs)

    def projected(self, direction: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The 1-D mixture of x . u for unit directions u (L, D): means (L, K), stds (L, K)."""
        u = torch.as_tensor(direction, dtype=torch.float64)
        return u @ self.means.T, torch.einsum("ld,kde,le->lk", u, self.covs, u).sqrt()


def log_expected_similarity(means: torch.Tensor, spread: torch.Tensor, y: torch.Tensor, lam) -> torch.Tensor:
    """log E[exp(-lam ||x0 - y||^2)] for x0 ~ N(mu, V), given mu (..., K, D) and spread = I + 2 lam V
    (K, D, D): -1/2 log det(spread) - lam (mu - y)^T spread^-1 (mu - y) -> (..., K)."""
    diff = means - y
    solved = torch.linalg.solve(spread.expand(*diff.shape[:-1], *spread.shape[-2:]), diff)
    return -0.5 * torch.logdet(spread) - lam * (diff * solved).sum(-1)


def projected_quantiles(mixture: GaussianMixture, directions: torch.Tensor, n: int) -> torch.Tensor:
    """Quantiles (L, n) at (i - 1/2) / n of the mixture projected on each direction (bisection)."""
    means, stds = mixture.projected(directions)  # (L, K)
    q = (torch.arange(n, dtype=torch.float64) + 0.5) / n
    lo = (means - 8 * stds).min(dim=1).values[:, None].expand(-1, n).clone()
    hi = (means + 8 * stds).max(dim=1).values[:, None].expand(-1, n).clone()
    for _ in range(40):  # the width halves each time: 2^-40 of 16 std
        mid = 0.5 * (lo + hi)
        cdf = (mixture.weights * torch.special.ndtr((mid[:, :, None] - means[:, None]) / stds[:, None])).sum(-1)
        below = cdf < q
        lo = torch.where(below, mid, lo)
        hi = torch.where(below, hi, mid)
    return 0.5 * (lo + hi)


class MixtureOptimalDenoiser(nn.Module):
    """The exact epsilon-predictor of a Gaussian-mixture prior under ``schedule``; (x (N, D), i) -> eps.

    ``ideal_guidance`` gives g* in closed form, so the library's ``ideal`` mode runs on it, and
    every other mode runs on it through the same sampler as an image model.
    """

    def __init__(self, mixture: GaussianMixture, schedule: NoiseSchedule):
        super().__init__()
        self.mixture = mixture
        self.register_buffer("alpha_bar", schedule.alpha_bar.double())
        self.schedule_config = schedule.to_config()
        self._levels: dict[int, dict] = {}

    def _alpha_bar(self, index) -> float:
        return float(self.alpha_bar[int(torch.as_tensor(index).reshape(-1)[0])])

    def level(self, index) -> dict:
        """What does not depend on x at one noise level (cached): the noisy components' means
        ``centre`` (K, D), inverse covariances ``inv`` and log-normalisers ``log_norm`` (K,),
        the gains G_k and posterior covariances V_k (K, D, D)."""
        i = int(torch.as_tensor(index).reshape(-1)[0])
        if i not in self._levels:
            a = float(self.alpha_bar[i])
            s = self.mixture.covs
            noisy = self.mixture.noisy(a)
            inv = torch.linalg.inv(noisy.covs)
            gain = math.sqrt(a) * s @ inv  # G_k = sqrt(a) S_k C_k^-1
            var = s - math.sqrt(a) * gain @ s
            log_norm = (self.mixture.weights.log() - 0.5 * torch.logdet(noisy.covs)
                        - 0.5 * self.mixture.dims * math.log(2 * math.pi))
            self._levels[i] = {"centre": noisy.means, "inv": inv, "log_norm": log_norm, "gain": gain,
                               "var": 0.5 * (var + var.transpose(1, 2))}
        return self._levels[i]

    def posterior(self, x: torch.Tensor, index) -> dict:
        """At code index ``index`` (one level for the batch): ``resp`` p(k | x) (N, K), ``means``
        E[x0 | x, k] (N, K, D), ``var`` V_k (K, D, D), ``gain`` G_k (K, D, D), ``score`` s_k (N, K, D)."""
        level = self.level(index)
        centred = x.double()[:, None, :] - level["centre"]  # (N, K, D)
        score = -torch.einsum("kij,nkj->nki", level["inv"], centred)
        resp = torch.softmax(level["log_norm"] + 0.5 * (centred * score).sum(-1), dim=1)
        return {"resp": resp, "means": self.mixture.means + torch.einsum("kij,nkj->nki", level["gain"], centred),
                "var": level["var"], "gain": level["gain"], "score": score}

    def clean_estimate(self, x: torch.Tensor, index) -> torch.Tensor:
        """E[x0 | x_t] (N, D), float64."""
        post = self.posterior(x, index)
        return torch.einsum("nk,nkd->nd", post["resp"], post["means"])

    def forward(self, x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        a = self._alpha_bar(index)
        eps = (x.double() - math.sqrt(a) * self.clean_estimate(x, index)) / math.sqrt(1 - a)
        return eps.to(x.dtype)

    def log_expected_similarity(self, x: torch.Tensor, index: int, y: torch.Tensor, lam: float) -> torch.Tensor:
        """log E[r(x0) | x_t] (N,) in closed form (index -1: x is x0, log r(x))."""
        y = y.double()
        if index < 0:
            return -lam * ((x.double() - y) ** 2).sum(-1)
        post = self.posterior(x, index)
        spread = torch.eye(self.mixture.dims, dtype=torch.float64) + 2 * lam * post["var"]
        per_component = log_expected_similarity(post["means"], spread, y[:, None, :], lam)
        return torch.logsumexp(post["resp"].log() + per_component, dim=1)

    def ideal_guidance(self, x: torch.Tensor, index: int, y: torch.Tensor, lam: torch.Tensor) -> torch.Tensor:
        """g*(x) = grad_x log E[exp(-lam ||x0 - y||^2) | x_t = x] (N, D) (index -1: x is x0);
        ``lam`` (N,) must be one value for the batch."""
        lam = torch.as_tensor(lam, dtype=torch.float64).reshape(-1)
        if float(lam.max() - lam.min()) > 0:
            raise AnomsynthError("the mixture's ideal guidance takes one lam for the whole batch")
        lam = float(lam[0])
        y = y.double()
        if index < 0:
            return (-2.0 * lam * (x.double() - y)).to(x.dtype)
        post = self.posterior(x, index)
        spread_inv = torch.linalg.inv(torch.eye(self.mixture.dims, dtype=torch.float64) + 2 * lam * post["var"])
        diff = post["means"] - y[:, None, :]  # (N, K, D)
        solved = torch.einsum("kij,nkj->nki", spread_inv, diff)
        log_c = 0.5 * torch.logdet(spread_inv) - lam * (diff * solved).sum(-1)  # log E[r | x, k], (N, K)
        rho = torch.softmax(post["resp"].log() + log_c, dim=1)
        h = -2.0 * lam * torch.einsum("kji,nkj->nki", post["gain"], solved)  # -2 lam G_k^T spread^-1 (mu_k - y)
        mean_score = torch.einsum("nk,nkd->nd", post["resp"], post["score"])
        g = torch.einsum("nk,nkd->nd", rho, post["score"] + h) - mean_score
        return g.to(x.dtype)


def mixture_denoiser(mixture: GaussianMixture, schedule: NoiseSchedule | None = None) -> Denoiser:
    """A Denoiser for the mixture's data (epsilon prediction, no clipping), like ``gaussian_denoiser``."""
    schedule = schedule or NoiseSchedule.named("linear", 1000)
    network = MixtureOptimalDenoiser(mixture, schedule)
    spec = {"type": "mixture2d.MixtureOptimalDenoiser", "components": mixture.to_components(),
            "schedule": schedule.to_config()}
    return Denoiser(network, schedule, "epsilon", None, clip_x0=False, spec=spec,
                    description=f"analytic Gaussian mixture ({len(mixture.weights)} components)")
