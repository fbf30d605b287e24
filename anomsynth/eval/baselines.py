"""Table I's density baselines as estimators on pixel features, and their per-image maps.

Estimators follow scikit-learn's shape: parameters in ``__init__``, ``fit(X)`` learns from
``X (N, C)`` feature vectors of *training* pixels only, ``anomaly_score(X) -> (N,)`` (higher =
more anomalous), ``score(X)`` = mean log-likelihood (higher = better, sklearn's convention).

- :class:`GMMBaseline`: a 20-component Gaussian mixture (scikit-learn), score = negative
  log-likelihood (paper row 2).
- :class:`NearestNeighbourBaseline`: 50,000 training feature vectors sampled at random, score =
  Euclidean distance to the nearest one (scikit-learn ``NearestNeighbors``; paper row 3).
- :class:`FlowBaseline`: a masked autoregressive flow (zuko) whose base distribution is a
  Gaussian mixture (as Ancha et al. 2024), score = negative log-likelihood (paper row 4).

Features are first standardised and, when ``pca`` is set, projected on their top ``pca``
principal directions (fit on the same training features): full-covariance densities in hundreds
of dimensions are slow and ill-conditioned on one CPU core. ``pca=None`` keeps every dimension.

:class:`FeatureMapBaseline` turns an estimator into an anomaly map: dense features of the input
image ``(1, C, h, w)`` (any extractor of :mod:`anomsynth.analysis.features`, e.g. ``unet``),
one score per feature cell, bilinear upsampling to ``(H, W)``, then the segment mean over the
analysis package's segments ("+ SAM" in the paper; superpixels offline). SSIM, the remaining
baseline of Table I, compares the input with its edit and so is a method of the analysis
package (``features="ssim"``), see :mod:`anomsynth.eval.methods`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from anomsynth.errors import AnomsynthError


class _Projection:
    """Standardise, then optionally PCA-project, feature vectors (fit on training features)."""

    def _fit_projection(self, X: np.ndarray) -> np.ndarray:
        from sklearn.decomposition import PCA
        from sklearn.preprocessing import StandardScaler

        X = _check_features(X)
        self.scaler_ = StandardScaler().fit(X)
        Z = self.scaler_.transform(X)
        self.pca_ = None
        if self.pca is not None and self.pca < Z.shape[1]:
            self.pca_ = PCA(n_components=int(self.pca), random_state=self.random_state).fit(Z)
            Z = self.pca_.transform(Z)
        return Z

    _fitted_attribute = "scaler_"

    def _project(self, X: np.ndarray) -> np.ndarray:
        if not hasattr(self, "scaler_") or not hasattr(self, self._fitted_attribute):
            raise AnomsynthError(f"{type(self).__name__} is not fitted; call fit(X) first")
        Z = self.scaler_.transform(_check_features(X))
        return self.pca_.transform(Z) if self.pca_ is not None else Z


def _check_features(X) -> np.ndarray:
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or len(X) == 0:
        raise AnomsynthError(f"features must be a non-empty (N, C) array, got shape {X.shape}")
    if not np.isfinite(X).all():
        raise AnomsynthError("features contain NaN or inf")
    return X


class GMMBaseline(_Projection):
    """Gaussian mixture density; anomaly score = negative log-likelihood."""

    _fitted_attribute = "gmm_"

    def __init__(self, n_components: int = 20, covariance_type: str = "full", pca: int | None = 32,
                 reg_covar: float = 1e-4, max_iter: int = 200, random_state: int = 0):
        self.n_components, self.covariance_type, self.pca = n_components, covariance_type, pca
        self.reg_covar, self.max_iter, self.random_state = reg_covar, max_iter, random_state

    def fit(self, X) -> GMMBaseline:
        from sklearn.mixture import GaussianMixture

        Z = self._fit_projection(X)
        if len(Z) < self.n_components:
            raise AnomsynthError(
                f"GMM with {self.n_components} components needs at least that many samples, got {len(Z)}"
            )
        self.gmm_ = GaussianMixture(self.n_components, covariance_type=self.covariance_type, reg_covar=self.reg_covar,
                                    max_iter=self.max_iter, random_state=self.random_state).fit(Z)
        return self

    def log_likelihood(self, X) -> np.ndarray:
        Z = self._project(X)
        return self.gmm_.score_samples(Z)

    def anomaly_score(self, X) -> np.ndarray:
        return -self.log_likelihood(X)

    def score(self, X) -> float:
        return float(np.mean(self.log_likelihood(X)))


class NearestNeighbourBaseline(_Projection):
    """Distance to the nearest of ``n_samples`` stored training features."""

    _fitted_attribute = "index_"

    def __init__(self, n_samples: int = 50_000, pca: int | None = None, random_state: int = 0):
        self.n_samples, self.pca, self.random_state = n_samples, pca, random_state

    def fit(self, X) -> NearestNeighbourBaseline:
        from sklearn.neighbors import NearestNeighbors

        Z = self._fit_projection(X)
        if len(Z) > self.n_samples:
            keep = np.random.default_rng(self.random_state).choice(len(Z), self.n_samples, replace=False)
            Z = Z[np.sort(keep)]
        self.index_ = NearestNeighbors(n_neighbors=1, algorithm="brute").fit(Z.astype(np.float32))
        self.n_stored_ = len(Z)
        return self

    def anomaly_score(self, X) -> np.ndarray:
        distance, _ = self.index_.kneighbors(self._project(X).astype(np.float32), n_neighbors=1)
        return distance[:, 0].astype(np.float64)

    def score(self, X) -> float:
        return -float(np.mean(self.anomaly_score(X)))


class FlowBaseline(_Projection):
    """Masked autoregressive flow (zuko) with a Gaussian-mixture base; score = negative log-likelihood."""

    _fitted_attribute = "flow_"

    def __init__(self, transforms: int = 3, hidden_features: tuple[int, ...] = (128, 128), components: int = 8,
                 pca: int | None = 32, steps: int = 1500, batch_size: int = 512, lr: float = 1e-3,
                 random_state: int = 0):
        self.transforms, self.hidden_features, self.components = transforms, tuple(hidden_features), components
        self.pca, self.steps, self.batch_size, self.lr, self.random_state = pca, steps, batch_size, lr, random_state

    def _build(self, features: int):
        import zuko

        maf = zuko.flows.MAF(features, transforms=self.transforms, hidden_features=self.hidden_features)
        return zuko.flows.Flow(maf.transform, zuko.flows.GMM(features, components=self.components))

    def fit(self, X) -> FlowBaseline:
        Z = torch.as_tensor(self._fit_projection(X), dtype=torch.float32)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.random_state)
            flow = self._build(Z.shape[1])
            optimizer = torch.optim.Adam(flow.parameters(), lr=self.lr)
            generator = torch.Generator().manual_seed(self.random_state)
            self.losses_ = []
            for _ in range(self.steps):
                batch = Z[torch.randint(len(Z), (min(self.batch_size, len(Z)),), generator=generator)]
                loss = -flow().log_prob(batch).mean()
                optimizer.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(flow.parameters(), 10.0)
                optimizer.step()
                self.losses_.append(float(loss.detach()))
        self.features_ = int(Z.shape[1])
        self.state_ = {k: v.detach().clone() for k, v in flow.state_dict().items()}
        self.flow_ = flow.eval()
        return self

    def __getstate__(self):  # pickle the weights, rebuild the module on load
        state = dict(self.__dict__)
        state.pop("flow_", None)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        if "state_" in state:
            self.flow_ = self._build(self.features_)
            self.flow_.load_state_dict(self.state_)
            self.flow_.eval()

    def log_likelihood(self, X) -> np.ndarray:
        Z = torch.as_tensor(self._project(X), dtype=torch.float32)
        with torch.no_grad():
            return self.flow_().log_prob(Z).double().numpy()

    def anomaly_score(self, X) -> np.ndarray:
        return -self.log_likelihood(X)

    def score(self, X) -> float:
        return float(np.mean(self.log_likelihood(X)))


ESTIMATORS = {"gmm": GMMBaseline, "nn": NearestNeighbourBaseline, "flow": FlowBaseline}


def make_estimator(name: str, **params):
    if name not in ESTIMATORS:
        raise AnomsynthError(f"unknown baseline {name!r}; choose one of {', '.join(ESTIMATORS)}")
    return ESTIMATORS[name](**params)


# ------------------------------------------------------------------------------------------
# Feature maps <-> feature vectors


def feature_cells(features: torch.Tensor) -> np.ndarray:
    """``(B, C, h, w)`` -> ``(B*h*w, C)`` float64 feature vectors."""
    b, c, h, w = features.shape
    return features.permute(0, 2, 3, 1).reshape(-1, c).double().cpu().numpy()


def collect_training_features(extractor, images, max_samples: int = 50_000, per_image: int | None = None,
                              batch_size: int = 8, seed: int = 0, progress: bool = False) -> np.ndarray:
    """Feature vectors of training images (iterable of ``(3, H, W)``): every cell, or
    ``per_image`` random cells per image; then at most ``max_samples`` at random. ``(N, C)``."""
    from tqdm.auto import tqdm

    rng = np.random.default_rng(seed)
    chunks, batch = [], []

    def flush():
        if not batch:
            return
        size = tuple(batch[0].shape[-2:])
        stacked = torch.stack([F.interpolate(b[None], size=size, mode="bilinear", align_corners=False)[0]
                               if tuple(b.shape[-2:]) != size else b for b in batch])
        cells = feature_cells(extractor(stacked))
        per = cells.shape[0] // len(batch)
        for k in range(len(batch)):
            part = cells[k * per:(k + 1) * per]
            if per_image is not None and per_image < len(part):
                part = part[np.sort(rng.choice(len(part), per_image, replace=False))]
            chunks.append(part.astype(np.float32))
        batch.clear()

    for image in tqdm(images, desc="training features", disable=not progress):
        batch.append(image)
        if len(batch) == batch_size:
            flush()
    flush()
    if not chunks:
        raise AnomsynthError("no training images to fit the baseline on")
    X = np.concatenate(chunks)
    if len(X) > max_samples:
        X = X[np.sort(rng.choice(len(X), max_samples, replace=False))]
    return X.astype(np.float64)


@dataclass
class FeatureMapBaseline:
    """A fitted estimator + a feature extractor (+ segments) -> anomaly maps ``(H, W)``."""

    estimator: object
    extractor: object
    segments: str = "superpixel"
    superpixels: int | None = None  # None: the analysis package's size-aware defaults
    min_segment_area: int | None = None

    def raw_map(self, image: torch.Tensor) -> np.ndarray:
        """Per-cell scores of ``image (3, H, W)``, bilinearly upsampled to ``(H, W)`` (float32)."""
        feats = self.extractor(image[None].float())  # (1, C, h, w)
        h, w = feats.shape[-2:]
        scores = self.estimator.anomaly_score(feature_cells(feats)).reshape(1, 1, h, w)
        up = F.interpolate(torch.from_numpy(scores), size=tuple(image.shape[-2:]), mode="bilinear", align_corners=False)
        return up[0, 0].numpy().astype(np.float32)

    def segment_levels(self, image: torch.Tensor) -> np.ndarray:
        """``(L, H, W)`` segmentations of ``image``, as the default analysis makes them."""
        from anomsynth.analysis.analyze import Analyzer
        from anomsynth.analysis.analyzer_config import AnalyzerConfig

        config = AnalyzerConfig(segments=self.segments, superpixels=self.superpixels,
                                min_segment_area=self.min_segment_area, embedding="none")
        return Analyzer(config).segment_levels(image)

    def anomaly_map(self, image: torch.Tensor) -> np.ndarray:
        from anomsynth.analysis.segments import segment_mean

        raw = self.raw_map(image)
        return segment_mean(raw, self.segment_levels(image)).astype(np.float32)


__all__ = ["GMMBaseline", "NearestNeighbourBaseline", "FlowBaseline", "FeatureMapBaseline", "ESTIMATORS",
           "make_estimator", "feature_cells", "collect_training_features"]
