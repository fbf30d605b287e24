"""Fitting the density baselines (GMM, nearest neighbour, flow) on ID training features."""

from __future__ import annotations

import time

import numpy as np

from anomsynth.eval.datasets import evenly_spaced
from anomsynth.eval.methods import Method


def fit_baselines(config, methods: list[Method], engine) -> dict[str, object]:
    """Fit every baseline method on ID training images -> {method name: fitted estimator}.

    The estimators stay in memory (Ray hands them to its workers); nothing is pickled to disk. A
    resumed run fits them again, to the same result (fixed seeds), and reuses its cached maps.
    ``engine`` provides the feature extractors (:meth:`Engine.extractor`).
    """
    from tqdm.auto import tqdm

    from anomsynth.eval.baselines import collect_training_features, make_estimator

    fitted = {}
    source = config.source()
    train_items = None
    features_cache: dict[tuple, np.ndarray] = {}
    for method in methods:
        if not method.is_baseline:
            continue
        o = dict(method.baseline_options)
        feature_key = (o.get("features", "unet"), o.get("weights"))
        if feature_key not in features_cache:
            if train_items is None:
                train_items = evenly_spaced(source.train_items(), config.fit_images)

            def images():
                for item in train_items:
                    image, label = source.load(item)
                    if source.is_id_training_label(label):
                        yield image

            extractor = engine.extractor(*feature_key)
            features_cache[feature_key] = collect_training_features(
                extractor, images(), max_samples=config.fit_samples, seed=config.seed, progress=config.progress)
        params = {k: v for k, v in o.items() if k not in ("features", "weights", "segments", "superpixels",
                                                          "min_segment_area")}
        if method.baseline == "nn":
            params.setdefault("n_samples", config.fit_samples)
        started = time.perf_counter()
        if config.progress:
            tqdm.write(f"fitting {method.name} on {len(features_cache[feature_key])} training features")
        estimator = make_estimator(method.baseline, random_state=config.seed, **params).fit(features_cache[feature_key])
        estimator.fit_seconds_ = time.perf_counter() - started
        fitted[method.name] = estimator
    return fitted


__all__ = ["fit_baselines"]
