"""Is this input inside the world the built-in model knows? A cheap domain check.

The built-in model is a small diffusion model of a 64x80 procedural off-road world. On anything
else (a real photo) its anomaly map means nothing. :func:`check_domain` scores an input against
that world and says so.

The statistic (chosen on validation scenes against photos that scikit-image ships, see
``experiments/domain_calibration.py``): the input is resized to the model's size and described by

* the model's own denoising error: ``log`` of the mean squared error of its clean-image estimate
  mu0(x_t) at a few noise levels t (fixed noise, so the score is deterministic), and
* content descriptors: CIELAB mean and spread, chroma, gradient energy and the top/bottom
  brightness of the frame.

The score is the squared Mahalanobis distance of that vector to the world's validation scenes
(mean and shrunk covariance stored in ``domain.json`` beside the model); above the stored
threshold (a high quantile of the world's scores) the input is out of domain.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from anomsynth.errors import AnomsynthError
from anomsynth.imageio import resize, to_model_range

CALIBRATION_NAME = "domain.json"
FORMAT = "anomsynth-domain"
DEFAULT_TIMESTEPS = (50, 200, 400)  # code indices i = t - 1 of the denoising-error probes
DEFAULT_NOISE_SEED = 1234
GUIDE = "docs/paper-configuration.md"
CONTENT_NAMES = ("L_mean", "a_mean", "b_mean", "L_std", "a_std", "b_std", "chroma_mean", "grad_mean",
                 "grad_std", "top_L", "bottom_L")


@dataclass(frozen=True)
class DomainReport:
    """The verdict on one input: ``score`` above ``threshold`` means out of domain."""

    in_domain: bool
    score: float
    threshold: float
    model: str
    message: str

    def to_dict(self) -> dict:
        return {"in_domain": self.in_domain, "score": self.score, "threshold": self.threshold,
                "model": self.model, "message": self.message}


@dataclass
class DomainCalibration:
    """What a model's ``domain.json`` holds: the statistic's settings, the world's mean and
    inverse covariance of the descriptor vector ``(D,)``, and the threshold on the score."""

    timesteps: tuple[int, ...]
    mean: np.ndarray  # (D,)
    precision: np.ndarray  # (D, D) inverse of the shrunk covariance
    threshold: float
    model: str = "default"
    noise_seed: int = DEFAULT_NOISE_SEED
    features: tuple[str, ...] = ()
    image_size: tuple[int, int] | None = None  # (H, W) of the model it was made for
    info: dict = field(default_factory=dict)

    def applies_to(self, denoiser) -> bool:
        """False for a denoiser of another size than the calibration's model."""
        size = tuple(denoiser.image_size) if denoiser.image_size else None
        return self.image_size is None or size == tuple(self.image_size)

    def to_json(self) -> dict:
        return {"format": FORMAT, "version": 1, "model": self.model, "statistic": "mahalanobis2",
                "image_size": list(self.image_size) if self.image_size else None, "timesteps": list(self.timesteps),
                "noise_seed": self.noise_seed, "features": list(self.features),
                "threshold": self.threshold, "mean": self.mean.tolist(), "precision": self.precision.tolist(),
                "info": self.info}

    @classmethod
    def from_json(cls, data: dict, source: str = "domain.json") -> DomainCalibration:
        if data.get("format") != FORMAT:
            raise AnomsynthError(f"{source} is not a domain calibration (format {data.get('format')!r})")
        mean = np.asarray(data["mean"], np.float64)
        precision = np.asarray(data["precision"], np.float64)
        if precision.shape != (len(mean), len(mean)):
            raise AnomsynthError(f"{source}: precision {precision.shape} does not match mean ({len(mean)},)")
        return cls(tuple(int(t) for t in data["timesteps"]), mean, precision, float(data["threshold"]),
                   str(data.get("model", "default")), int(data.get("noise_seed", DEFAULT_NOISE_SEED)),
                   tuple(data.get("features", ())), tuple(data["image_size"]) if data.get("image_size") else None,
                   dict(data.get("info", {})))

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.write_text(json.dumps(self.to_json(), indent=1) + "\n")
        return path


def model_directory(spec) -> Path | None:
    """The folder a model spec's files live in: the built-in model's for ``default``, the folder
    itself, a file's folder; None for anything else (a hub name)."""
    from anomsynth.diffusion.loaders import DEFAULT_MODEL_DIR

    if spec is None or str(spec) == "default":
        return DEFAULT_MODEL_DIR
    path = Path(str(spec))
    return path if path.is_dir() else path.parent if path.is_file() else None


def load_domain_calibration(model_dir: str | Path | None) -> DomainCalibration | None:
    """The ``domain.json`` in (or beside) ``model_dir``; None where there is none (a user's model)."""
    if model_dir is None:
        return None
    path = Path(model_dir)
    if path.is_file():
        path = path if path.name == CALIBRATION_NAME else path.parent / CALIBRATION_NAME
    else:
        path = path / CALIBRATION_NAME
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise AnomsynthError(f"cannot read domain calibration {path}: {error}") from None
    return DomainCalibration.from_json(data, str(path))


# --- the descriptor vector ---------------------------------------------------------------------


def model_input(image: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(3, H, W) in [0, 1] at any size -> (3, h, w) at the model's size."""
    if image.ndim != 3 or image.shape[0] != 3:
        raise AnomsynthError(f"the domain check takes one (3, H, W) image, got shape {tuple(image.shape)}")
    return resize(image.float().clamp(0, 1), tuple(size))


@torch.no_grad()
def denoising_errors(image: torch.Tensor, denoiser, timesteps=DEFAULT_TIMESTEPS,
                     seed: int = DEFAULT_NOISE_SEED) -> np.ndarray:
    """``log`` MSE of mu0(x_t) to the input, one per timestep index: ``(len(timesteps),)``.

    ``image`` (3, h, w) in [0, 1] at the model's size; one batched network call with fixed noise.
    """
    from anomsynth.diffusion.noise_schedule import alpha_bar_at, q_sample

    x0 = to_model_range(image)[None].to(denoiser.device).expand(len(timesteps), -1, -1, -1)
    generator = torch.Generator().manual_seed(seed)
    eps = torch.randn(x0.shape, generator=generator).to(x0)
    index = torch.as_tensor(timesteps, dtype=torch.long)
    x_t = q_sample(x0, eps, alpha_bar_at(denoiser.schedule, index).to(x0))
    mu0 = denoiser.predict(x_t, index.to(x0.device)).x0.clamp(-1, 1)
    return torch.log((mu0 - x0).square().mean(dim=(1, 2, 3)) + 1e-6).double().cpu().numpy()


def content_descriptors(image: torch.Tensor) -> np.ndarray:
    """Colour and texture statistics of (3, h, w) in [0, 1]: ``(11,)`` (see ``CONTENT_NAMES``)."""
    from skimage.color import rgb2lab

    lab = rgb2lab(image.permute(1, 2, 0).double().cpu().numpy())  # (h, w, 3)
    L = lab[..., 0] / 100.0
    chroma = np.hypot(lab[..., 1], lab[..., 2]) / 100.0
    gy, gx = np.gradient(L)
    grad = np.log(np.hypot(gx, gy) + 1e-3)
    third = max(1, L.shape[0] // 3)
    return np.array([L.mean(), lab[..., 1].mean() / 100, lab[..., 2].mean() / 100, L.std(),
                     lab[..., 1].std() / 100, lab[..., 2].std() / 100, chroma.mean(), grad.mean(), grad.std(),
                     L[:third].mean(), L[-third:].mean()])


def descriptor(image: torch.Tensor, denoiser, timesteps=DEFAULT_TIMESTEPS,
               seed: int = DEFAULT_NOISE_SEED) -> np.ndarray:
    """The vector the score is taken on: denoising errors then content descriptors ``(T + 11,)``."""
    small = model_input(image, denoiser.image_size or tuple(image.shape[-2:]))
    return np.concatenate([denoising_errors(small, denoiser, timesteps, seed), content_descriptors(small)])


def feature_names(timesteps=DEFAULT_TIMESTEPS) -> tuple[str, ...]:
    return tuple(f"log_mse_t{t + 1}" for t in timesteps) + CONTENT_NAMES


def mahalanobis2(vectors: np.ndarray, mean: np.ndarray, precision: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distances of ``(N, D)`` vectors: ``(N,)``."""
    d = np.atleast_2d(vectors) - mean
    return np.einsum("nd,de,ne->n", d, precision, d)


def fit_gaussian(vectors: np.ndarray, shrinkage: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Mean ``(D,)`` and precision ``(D, D)`` of ``(N, D)`` vectors, the covariance shrunk
    toward its diagonal by ``shrinkage``."""
    mean = vectors.mean(axis=0)
    cov = np.cov(vectors, rowvar=False)
    cov = (1 - shrinkage) * cov + shrinkage * np.diag(np.diag(cov))
    return mean, np.linalg.inv(cov)


# --- the verdict -------------------------------------------------------------------------------


def out_of_domain_message(model: str, size: tuple[int, int] | None) -> str:
    side = f"{size[0]}x{size[1]} " if size else ""
    return (f"This input is not a scene of the world the {model} model knows (a small model of a {side}procedural "
            f"off-road world): its anomaly map means nothing here. For real photos use the paper's configuration "
            f"with real weights ({GUIDE}).")


def check_domain(image: torch.Tensor, denoiser, calibration: DomainCalibration) -> DomainReport:
    """Score one image ``(3, H, W)`` in [0, 1] (any size) against the model's world."""
    vector = descriptor(image, denoiser, calibration.timesteps, calibration.noise_seed)
    if len(vector) != len(calibration.mean):
        raise AnomsynthError(f"domain calibration has {len(calibration.mean)} features, the check made {len(vector)}")
    score = float(mahalanobis2(vector, calibration.mean, calibration.precision)[0])
    inside = bool(score <= calibration.threshold)
    size = tuple(denoiser.image_size) if denoiser.image_size else None
    message = (f"In the {calibration.model} model's domain (its {size[0]}x{size[1]} procedural off-road world)."
               if inside and size else
               "In the model's domain." if inside else out_of_domain_message(calibration.model, size))
    return DomainReport(inside, round(score, 4), round(float(calibration.threshold), 4), calibration.model, message)
