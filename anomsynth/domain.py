"""Is this input a scene of the world the model knows? The domain check.

The built-in model is a small diffusion model of a 64x80 procedural off-road world. On anything
else (a real photo) its anomaly map means nothing. :func:`check_domain` asks whether the image as
a whole is that world: an anomaly covers a minority of a scene, while a real photo differs
everywhere, in how the model denoises it and in its colours.

The statistic (chosen on a tuning set of world scenes and photos, reported on a held-out one:
``experiments/domain_calibration.py``, docs/domain.md):

1. The input is resized to the model's size (for steps 1-4 its own resolution does not matter; ``preblur``, off
   in the shipped calibration, would blur it to a fixed sharpness first), noised with fixed noise
   at a few timesteps t, and denoised twice: by the model (its clean-image estimate
   mu0(x_t)) and by a Gaussian blur of x_t / sqrt(alpha_bar_t) (the blur width that does best on
   this image, of a few).
2. Per ``patch x patch`` patch (8 x 8 pixels: an 8 x 10 grid at 64x80) and t:
   ``log MSE(model) - log MSE(blur)``, standardised by the world's patches (mean and spread per
   t): a likelihood ratio in spirit (the model's raw error mostly measures how complex an image
   is; the ratio asks whether the model knows *this* content). The world's patches centre on 0,
   content the model does not know scores high. A patch's score is the mean over t.
3. Per patch, its mean CIELAB colour and the log of its spread (:func:`patch_colours`).
4. The image's summary (:func:`image_features`): the lower and middle quantiles of its patch
   ratios (per t and averaged; the top quarter, where an anomaly sits, is left out), its colours'
   mean, spread and extremes over the patches, and its share of colourless pixels.
5. Three log-odds that the image is not the world: a logistic model of that summary
   (:func:`foreign_logit`), small convolutional nets that read the model-size image, and detail
   nets that read it at its own resolution, where the world's renderer and a camera leave
   different fine textures (:mod:`anomsynth.domain_net`); all three fitted on world scenes against
   photos. The score is their weighted sum; out of domain above the threshold (a high quantile of
   the scores of world scenes none was fitted on). A grayscale image (most pixels without colour)
   is out as well: the world renders in colour.

The model's ``domain.json`` stores every choice; :class:`DomainReport` is the verdict.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torchvision.transforms.functional import gaussian_blur

from anomsynth.domain_net import DomainNets, detail_input, load_domain_net, net_logit, save_domain_net
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import resize, to_model_range

CALIBRATION_NAME = "domain.json"
FORMAT = "anomsynth-domain"
VERSION = 5
READS = (4, 5)  # version 4: no detail nets
DEFAULT_TIMESTEPS = (49, 99, 199, 399)  # code indices i = t - 1 of the denoising probes
DEFAULT_SIGMAS = (0.5, 1.0, 1.5, 2.5, 4.0)  # the generic denoiser's blur widths (pixels at the model's size)
DEFAULT_NOISE_SEED = 1234
DEFAULT_PATCH = 8
FEATURE_QUANTILES = (0.1, 0.25, 0.5, 0.75)  # of the patch ratios: the top quarter (an anomaly) is left out
COLOUR_QUANTILES = (0.05, 0.95)  # of the patches' mean L, a and b
GRAY_SPREAD = 2 / 255  # a pixel whose channels differ by at most this has no colour
GUIDE = "docs/domain.md"  # what the verdict means and what to do (in the app: its "About the model's world" panel)


@dataclass(frozen=True)
class DomainReport:
    """The verdict on one input: ``score`` (a weighted sum of log-odds that it is not the
    model's world) above ``threshold``, or a grayscale image, means out of domain.

    ``unlike`` is the share of the image's patches whose denoising ratio lies above the world's
    usual range (where it differs from the world), ``gray`` the share of its pixels without
    colour, ``patch_scores`` the patches' ratio scores ``(rows, cols)``; ``features_logit``,
    ``net_logit`` and ``detail_logit`` are the log-odds the score sums (each times its weight).
    """

    in_domain: bool
    score: float
    threshold: float
    model: str
    message: str
    unlike: float = 0.0
    gray: float = 0.0
    patch_scores: np.ndarray | None = field(default=None, compare=False, repr=False)
    features_logit: float = 0.0
    net_logit: float = 0.0
    detail_logit: float = 0.0

    def to_dict(self) -> dict:
        return {"in_domain": self.in_domain, "score": self.score, "threshold": self.threshold,
                "unlike": self.unlike, "gray": self.gray, "features_logit": self.features_logit,
                "net_logit": self.net_logit, "detail_logit": self.detail_logit, "model": self.model,
                "message": self.message}


def feature_count(timesteps: int, quantiles: int = len(FEATURE_QUANTILES)) -> int:
    """The length of :func:`image_features`' summary: ratio quantiles per timestep and averaged,
    six colour means and six spreads, the L, a, b extremes, the gray share."""
    return timesteps * quantiles + quantiles + 12 + 3 * len(COLOUR_QUANTILES) + 1


def vector(values, n: int, default: float) -> np.ndarray:
    """``values`` as a float array, or ``n`` times ``default`` for None."""
    return np.full(n, default) if values is None else np.asarray(values, np.float64)


@dataclass
class DomainCalibration:
    """What a model's ``domain.json`` holds: the statistic's settings, the world's patch ratio mean
    and spread per timestep ``(T,)``, the logistic model of the image summary (its standardisation
    ``feature_centre`` / ``feature_scale`` and ``weights`` ``(F,)``, ``bias``; None: all zero) and
    the domain nets (``net_file`` beside ``domain.json``, loaded into ``net``; None: no nets), the
    detail nets (``detail_file``, loaded into ``detail``) and the threshold on the score
    ``feature_weight * logistic log-odds + net_weight * net log-odds + detail_weight * detail log-odds``.
    ``patch_limit`` is the patch score above which a patch counts as unlike the world (the
    report's ``unlike``)."""

    timesteps: tuple[int, ...]
    ratio_mean: np.ndarray  # (T,)
    ratio_std: np.ndarray  # (T,)
    threshold: float
    weights: np.ndarray | None = None  # (F,)
    bias: float = 0.0
    feature_centre: np.ndarray | None = None  # (F,)
    feature_scale: np.ndarray | None = None  # (F,)
    patch_limit: float = 1.0
    sigmas: tuple[float, ...] = DEFAULT_SIGMAS
    patch: int = DEFAULT_PATCH
    gray_limit: float = 0.5  # out of domain where more than this share of the pixels has no colour
    preblur: float = 0.0  # the model-size input is blurred by this many pixels first (a fixed sharpness)
    model: str = "default"
    noise_seed: int = DEFAULT_NOISE_SEED
    image_size: tuple[int, int] | None = None  # (H, W) of the model it was made for
    info: dict = field(default_factory=dict)
    feature_weight: float = 1.0
    net_weight: float = 0.0
    net_file: str | None = None  # the domain net's file name, beside domain.json
    net: DomainNets | None = field(default=None, compare=False, repr=False)
    detail_weight: float = 0.0
    detail_file: str | None = None  # the detail nets' file name, beside domain.json
    detail: DomainNets | None = field(default=None, compare=False, repr=False)

    def __post_init__(self):
        n = feature_count(len(self.timesteps))
        self.weights, self.feature_centre = vector(self.weights, n, 0.0), vector(self.feature_centre, n, 0.0)
        self.feature_scale = vector(self.feature_scale, n, 1.0)
        shapes = {self.weights.shape, self.feature_centre.shape, self.feature_scale.shape}
        if shapes != {(n,)} or not (self.feature_scale > 0).all():
            raise AnomsynthError(f"a domain calibration with {len(self.timesteps)} timesteps needs {n} weights, "
                                 f"feature centres and feature scales (the scales above 0)")

    def applies_to(self, denoiser) -> bool:
        """False for a denoiser of another size than the calibration's model."""
        size = tuple(denoiser.image_size) if denoiser.image_size else None
        return self.image_size is None or size == tuple(self.image_size)

    def logit(self, features: np.ndarray) -> np.ndarray:
        """The log-odds that an image is not the world, of its summary ``(..., F)``."""
        return foreign_logit(features, self.feature_centre, self.feature_scale, self.weights, self.bias)

    def net_logit(self, image: torch.Tensor) -> float:
        """The domain nets' log-odds of a model-size image (3, h, w) in [0, 1]; 0 without nets."""
        return net_logit(self.net, image) if self.net is not None else 0.0

    def detail_logit(self, image: torch.Tensor) -> float:
        """The detail nets' log-odds of an image (3, H, W) in [0, 1] at its own size; 0 without them."""
        return net_logit(self.detail, detail_input(image)) if self.detail is not None else 0.0

    def score(self, features_logit: float, net: float, detail: float = 0.0) -> float:
        """The verdict's score from the log-odds."""
        return self.feature_weight * features_logit + self.net_weight * net + self.detail_weight * detail

    def to_json(self) -> dict:
        return {"format": FORMAT, "version": VERSION, "model": self.model,
                "statistic": "patch-denoising-ratio-colour-logistic-and-net",
                "image_size": list(self.image_size) if self.image_size else None, "patch": self.patch,
                "timesteps": list(self.timesteps), "sigmas": list(self.sigmas), "noise_seed": self.noise_seed,
                "ratio_mean": self.ratio_mean.tolist(), "ratio_std": self.ratio_std.tolist(),
                "feature_quantiles": list(FEATURE_QUANTILES), "colour_quantiles": list(COLOUR_QUANTILES),
                "feature_centre": self.feature_centre.tolist(), "feature_scale": self.feature_scale.tolist(),
                "weights": self.weights.tolist(), "bias": self.bias, "feature_weight": self.feature_weight,
                "net": {"file": self.net_file, "weight": self.net_weight} if self.net_file else None,
                "detail": {"file": self.detail_file, "weight": self.detail_weight} if self.detail_file else None,
                "threshold": self.threshold,
                "patch_limit": self.patch_limit, "gray_limit": self.gray_limit, "preblur": self.preblur,
                "info": self.info}

    @classmethod
    def from_json(cls, data: dict, source: str = "domain.json") -> DomainCalibration:
        if data.get("format") != FORMAT:
            raise AnomsynthError(f"{source} is not a domain calibration (format {data.get('format')!r})")
        if data.get("version") not in READS:
            raise AnomsynthError(f"{source} is a version {data.get('version')} domain calibration; this anomsynth "
                                 f"reads versions {' and '.join(map(str, READS))} (remake it with "
                                 f"experiments/domain_calibration.py)")
        if (tuple(data.get("feature_quantiles", FEATURE_QUANTILES)) != FEATURE_QUANTILES
                or tuple(data.get("colour_quantiles", COLOUR_QUANTILES)) != COLOUR_QUANTILES):
            raise AnomsynthError(f"{source} summarises images by other quantiles than this anomsynth "
                                 f"({FEATURE_QUANTILES}, {COLOUR_QUANTILES}); remake it")
        timesteps = tuple(int(t) for t in data["timesteps"])
        mean, std = np.asarray(data["ratio_mean"], np.float64), np.asarray(data["ratio_std"], np.float64)
        if mean.shape != (len(timesteps),) or std.shape != mean.shape or not (std > 0).all():
            raise AnomsynthError(f"{source}: ratio_mean / ratio_std need one value per timestep ({len(timesteps)}), "
                                 f"the spreads above 0")
        net, detail = data.get("net") or {}, data.get("detail") or {}
        return cls(timesteps, mean, std, float(data["threshold"]), data.get("weights"), float(data.get("bias", 0.0)),
                   data.get("feature_centre"), data.get("feature_scale"), float(data.get("patch_limit", 1.0)),
                   tuple(float(x) for x in data.get("sigmas", DEFAULT_SIGMAS)), int(data.get("patch", DEFAULT_PATCH)),
                   float(data.get("gray_limit", 0.5)), float(data.get("preblur", 0.0)),
                   str(data.get("model", "default")),
                   int(data.get("noise_seed", DEFAULT_NOISE_SEED)),
                   tuple(data["image_size"]) if data.get("image_size") else None, dict(data.get("info", {})),
                   float(data.get("feature_weight", 1.0)), float(net.get("weight", 0.0)), net.get("file"),
                   detail_weight=float(detail.get("weight", 0.0)), detail_file=detail.get("file"))

    def save(self, path: str | Path) -> Path:
        """Write ``domain.json`` to ``path`` (its folder made if missing) and the nets, if any, beside it."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_json(), indent=1) + "\n")
        if self.net is not None and self.net_file:
            save_domain_net(self.net, path.parent / self.net_file)
        if self.detail is not None and self.detail_file:
            save_domain_net(self.detail, path.parent / self.detail_file)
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
    calibration = DomainCalibration.from_json(data, str(path))
    if calibration.net_file:
        calibration.net = load_domain_net(path.parent / calibration.net_file)
    if calibration.detail_file:
        calibration.detail = load_domain_net(path.parent / calibration.detail_file)
    return calibration


# --- the patch ratios --------------------------------------------------------------------------


def model_input(image: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(3, H, W) in [0, 1] at any size -> (3, h, w) at the model's size."""
    if image.ndim != 3 or image.shape[0] != 3:
        raise AnomsynthError(f"the domain check takes one (3, H, W) image, got shape {tuple(image.shape)}")
    return resize(image.float().clamp(0, 1), tuple(size))


def patch_mean(values: torch.Tensor, patch: int) -> torch.Tensor:
    """(C, h, w) -> (C, h // patch, w // patch): the mean over each patch."""
    return F.avg_pool2d(values[None], patch)[0]


def blur_denoise(x_t: torch.Tensor, alpha_bar: torch.Tensor, sigma: float) -> torch.Tensor:
    """The generic denoiser: ``x_t / sqrt(alpha_bar)`` ((T, 3, h, w), alpha_bar (T,)) blurred by a
    Gaussian of ``sigma`` pixels, clipped to [-1, 1]."""
    scaled = x_t / alpha_bar.sqrt().view(-1, 1, 1, 1)
    radius = int(3 * sigma + 1)
    return gaussian_blur(scaled, [2 * radius + 1] * 2, [sigma] * 2).clamp(-1, 1)


@torch.no_grad()
def denoising_ratios(image: torch.Tensor, denoiser, timesteps=DEFAULT_TIMESTEPS, sigmas=DEFAULT_SIGMAS,
                     seed: int = DEFAULT_NOISE_SEED, patch: int = DEFAULT_PATCH) -> np.ndarray:
    """``log MSE(model) - log MSE(blur)`` per patch and timestep index: ``(T, h // patch, w // patch)``.

    ``image`` (3, h, w) in [0, 1] at the model's size; one batched network call with fixed noise; the
    blur is, per timestep, the one of ``sigmas`` with the least error over the whole image.
    """
    from anomsynth.diffusion.noise_schedule import alpha_bar_at, q_sample

    x0 = to_model_range(image)[None].expand(len(timesteps), -1, -1, -1)
    generator = torch.Generator().manual_seed(seed)
    eps = torch.randn(x0.shape, generator=generator)
    index = torch.as_tensor(timesteps, dtype=torch.long)
    alpha_bar = alpha_bar_at(denoiser.schedule, index).float()
    x_t = q_sample(x0, eps, alpha_bar)
    mu0 = denoiser.predict(x_t.to(denoiser.device), index.to(denoiser.device)).x0.clamp(-1, 1).float().cpu()
    model = (mu0 - x0).square().mean(dim=1)  # (T, h, w)
    blurred = torch.stack([(blur_denoise(x_t, alpha_bar, s) - x0).square().mean(dim=1) for s in sigmas])
    best = blurred.mean(dim=(2, 3)).argmin(dim=0)  # (T,) the best width per timestep
    generic = blurred[best, torch.arange(len(timesteps))]  # (T, h, w)
    ratio = torch.log(patch_mean(model, patch) + 1e-5) - torch.log(patch_mean(generic, patch) + 1e-5)
    return ratio.double().numpy()


def soften(image: torch.Tensor, sigma: float) -> torch.Tensor:
    """(3, h, w) blurred by a Gaussian of ``sigma`` pixels (0: as it is)."""
    if sigma <= 0:
        return image
    radius = int(3 * sigma + 1)
    return gaussian_blur(image[None], [2 * radius + 1] * 2, [sigma] * 2)[0]


def gray_share(image: torch.Tensor) -> float:
    """The share of the pixels of (3, h, w) in [0, 1] whose channels differ by at most GRAY_SPREAD."""
    spread = image.max(dim=0).values - image.min(dim=0).values
    return float((spread <= GRAY_SPREAD + 1e-6).float().mean())


def patch_colours(image: torch.Tensor, patch: int = DEFAULT_PATCH) -> np.ndarray:
    """(3, h, w) in [0, 1] -> (6, h // patch, w // patch): each patch's mean CIELAB colour (L, a, b)
    and the log of its spread per channel, ``log(sd + 0.5)``."""
    from skimage.color import rgb2lab

    lab = torch.from_numpy(rgb2lab(image.permute(1, 2, 0).double().clamp(0, 1).numpy())).permute(2, 0, 1)
    mean = patch_mean(lab, patch)
    spread = (patch_mean(lab.square(), patch) - mean.square()).clamp(min=0).sqrt()
    return torch.cat([mean, torch.log(spread + 0.5)]).numpy()


def image_measures(image: torch.Tensor, denoiser, calibration: DomainCalibration | None = None
                   ) -> tuple[np.ndarray, np.ndarray, float, torch.Tensor]:
    """``(ratios (T, R, C), colours (6, R, C), gray share, the image at the model's size (3, h, w))``
    of a (3, H, W) image at any size, with the calibration's settings (or the defaults)."""
    c = calibration
    small = model_input(image, denoiser.image_size or tuple(image.shape[-2:]))
    patch = c.patch if c else DEFAULT_PATCH
    if small.shape[-2] < patch or small.shape[-1] < patch:
        raise AnomsynthError(f"the domain check needs a model of at least {patch}x{patch} pixels")
    ratios = denoising_ratios(soften(small, c.preblur if c else 0.0), denoiser, c.timesteps if c else DEFAULT_TIMESTEPS,
                              c.sigmas if c else DEFAULT_SIGMAS, c.noise_seed if c else DEFAULT_NOISE_SEED, patch)
    return ratios, patch_colours(small, patch), gray_share(small), small


# --- the statistic (pure functions of arrays) ----------------------------------------------------


def ratio_moments(ratios: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The world's mean and spread per timestep ``(T,)`` of ``(N, T, R, C)`` patch ratios."""
    flat = np.moveaxis(ratios, 1, 0).reshape(ratios.shape[1], -1)
    return flat.mean(axis=1), flat.std(axis=1)


def patch_scores(ratios: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """Each patch's score, its ratios standardised per timestep and averaged over them:
    ``(..., R, C)`` for ``(..., T, R, C)``."""
    return ((ratios - mean[:, None, None]) / std[:, None, None]).mean(axis=-3)


def image_features(ratios: np.ndarray, colours: np.ndarray, gray: float, mean: np.ndarray,
                   std: np.ndarray) -> np.ndarray:
    """One image's summary ``(F,)`` (:func:`feature_count`) of its ratios ``(T, R, C)`` and patch
    colours ``(6, R, C)``: the FEATURE_QUANTILES of the standardised ratios per timestep
    (timestep-major), the same of the patch scores, the colours' mean and spread over the patches
    (six each), the COLOUR_QUANTILES of L, a and b over the patches (quantile-major), the gray
    share."""
    standard = ((ratios - mean[:, None, None]) / std[:, None, None]).reshape(len(ratios), -1)
    per_t = np.quantile(standard, FEATURE_QUANTILES, axis=1).T.ravel()
    overall = np.quantile(patch_scores(ratios, mean, std), FEATURE_QUANTILES)
    c = colours.reshape(len(colours), -1)
    extremes = np.quantile(c[:3], COLOUR_QUANTILES, axis=1).ravel()
    return np.concatenate([per_t, overall, c.mean(axis=1), c.std(axis=1), extremes, [gray]])


def foreign_logit(features: np.ndarray, centre: np.ndarray, scale: np.ndarray, weights: np.ndarray,
                  bias: float) -> np.ndarray:
    """A logistic model's log-odds ``(...,)`` of summaries ``(..., F)``: ``((x - centre) / scale) . w + b``."""
    return ((np.asarray(features) - centre) / scale) @ weights + bias


# --- the verdict -------------------------------------------------------------------------------


def out_of_domain_message(model: str, size: tuple[int, int] | None, gray: bool) -> str:
    side = f"{size[0]}x{size[1]} " if size else ""
    why = "a grayscale image; the world renders in colour" if gray else \
        "its texture and colours look unlike that world's"
    return (f"Not a scene of the world the {model} model knows ({why}): this demo's model knows only a synthetic "
            f"{side}off-road world, so its anomaly map means nothing here. Try one of the examples, or use the "
            f"paper's configuration with real weights ({GUIDE}).")


def check_domain(image: torch.Tensor, denoiser, calibration: DomainCalibration) -> DomainReport:
    """Score one image ``(3, H, W)`` in [0, 1] (any size) against the model's world."""
    ratios, colours, gray, small = image_measures(image, denoiser, calibration)
    if ratios.shape[0] != len(calibration.ratio_mean):
        raise AnomsynthError(f"domain calibration has {len(calibration.ratio_mean)} timesteps, the check made "
                             f"{ratios.shape[0]}")
    scores = patch_scores(ratios, calibration.ratio_mean, calibration.ratio_std)
    features = image_features(ratios, colours, gray, calibration.ratio_mean, calibration.ratio_std)
    features_logit, net = float(calibration.logit(features)), calibration.net_logit(small)
    detail = calibration.detail_logit(image.float().clamp(0, 1))
    score = calibration.score(features_logit, net, detail)
    unlike = float((scores > calibration.patch_limit).mean())
    grayscale = gray > calibration.gray_limit
    inside = bool(score <= calibration.threshold and not grayscale)
    size = tuple(denoiser.image_size) if denoiser.image_size else None
    if inside:
        world = f" (its {size[0]}x{size[1]} procedural off-road world)" if size else ""
        message = f"In the {calibration.model} model's domain{world}."
    else:
        message = out_of_domain_message(calibration.model, size, grayscale and score <= calibration.threshold)
    return DomainReport(inside, round(score, 4), round(float(calibration.threshold), 4), calibration.model, message,
                        round(unlike, 4), round(gray, 4), scores.astype(np.float32), round(features_logit, 4),
                        round(net, 4), round(detail, 4))
