"""The evaluation run: images x methods -> cached anomaly maps -> streaming metrics -> report.

Output folder ``OUT``::

    run.json                      settings the cached results depend on (checked on resume)
    items.json                    the evaluation list (all candidates; ``--n`` picks evenly spaced)
    class_frequencies.json        training-set pixel counts per class -> weights (metrics.py)
    cache/labels/<image>.npy      uint8 class ids
    cache/edits/<key>/<image>.npy edited image at the model's size, float32 (3, h, w)
    cache/maps/<method>/<image>.npz  anomaly map (float32 (H, W)) + min/max + timings
    results.json, table.md, pr_curves.png   (report.py)

Every per-image result is written as soon as it exists, so an interrupted run resumes where it
stopped; a result depends only on (image, its seed, settings), never on which worker made it or
in which order, so 1 worker and K Ray workers give identical numbers. Seeds: image ``i`` of
``items.json`` is edited with seed ``seed + i``.

Scale-out: ``workers > 1`` (or a Ray address) starts Ray (a local cluster unless ``ray_address``
is given) with one actor per worker; each actor loads the model once and receives images one by
one (dynamic sharding); results travel back to the driver, which alone writes the cache, so
workers need no shared file system. ``gpus_per_worker`` reserves GPUs per actor for multi-GPU
nodes.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from anomsynth.analysis.analyze import Analyzer, AnalyzerConfig
from anomsynth.diffusion.edit import EditConfig
from anomsynth.errors import AnomsynthError
from anomsynth.eval.datasets import Item, Source, class_pixel_counts, evenly_spaced
from anomsynth.eval.methods import Method, config_key, resolve_all
from anomsynth.eval.metrics import DEFAULT_BINS

RUN_FORMAT = "anomsynth-eval/1"


def eval_analysis_base() -> AnalyzerConfig:
    """The base analysis of every detector method: the pipeline's defaults, no t-SNE picture."""
    from anomsynth.pipeline import default_analysis

    return dataclasses.replace(default_analysis(), embedding="none")


@dataclass
class EvalConfig:
    """Everything a run depends on. ``edit`` / ``analysis`` are the base ("ours") settings."""

    dataset: str
    root: str
    out: str
    methods: list[str] | None = None
    n: int | None = None
    subset: str = "ood"
    split: str | None = None
    include_water: bool = False
    model: str = "default"
    device: str = "cpu"
    edit: EditConfig = field(default_factory=EditConfig)
    analysis: AnalyzerConfig = field(default_factory=eval_analysis_base)
    seed: int = 0
    bins: int = DEFAULT_BINS
    min_pred_size: int | None = None  # None: SMIYC's rule scaled to the image area
    min_gt_size: int | None = None
    weight_frames: int | None = 2000
    fit_images: int = 200
    fit_samples: int = 50_000
    workers: int = 1
    ray_address: str | None = None
    gpus_per_worker: float = 0.0
    threads_per_worker: int | None = None
    progress: bool = True
    plots: bool = True

    def source(self) -> Source:
        return Source(self.dataset, self.root, self.subset, self.split, self.include_water)

    def fingerprint(self) -> dict:
        """The settings cached per-image results depend on (methods and n may change on resume)."""
        return {"format": RUN_FORMAT, "dataset": self.dataset, "root": str(Path(self.root).resolve()),
                "subset": self.subset, "split": self.split, "include_water": self.include_water,
                "model": self.model, "edit": dataclasses.asdict(self.edit),
                "analysis": json.loads(json.dumps(dataclasses.asdict(self.analysis), default=str)),
                "seed": self.seed, "fit_images": self.fit_images, "fit_samples": self.fit_samples,
                "weight_frames": self.weight_frames}


# ------------------------------------------------------------------------------------------
# The per-process engine: one denoiser, shared feature extractors, cached edits


class Engine:
    """Computes the anomaly maps of a list of methods for one image at a time.

    Loads the denoiser once; builds one :class:`~anomsynth.pipeline.Detector` per distinct edit
    setting (all sharing the denoiser) and one Analyzer per analysis setting (all sharing the
    ``unet`` extractor); baselines come fitted in ``spec['baselines']``.
    """

    def __init__(self, spec: dict):
        self.spec = spec
        self.source = Source(**spec["source"])
        self.methods = [m for m in resolve_all(spec["methods"])]
        self.edit_base = EditConfig(**spec["edit"])
        self.analysis_base = AnalyzerConfig(**spec["analysis"])
        self.device = spec["device"]
        self._denoiser = None
        self._unet = None
        self._detectors: dict[str, object] = {}
        self._analyzers: dict[str, Analyzer] = {}
        self._extractors: dict[tuple, object] = {}
        self._baselines: dict[str, object] = {}

    @property
    def denoiser(self):
        if self._denoiser is None:
            from anomsynth.diffusion.models import load_model

            self._denoiser = load_model(self.spec["model"], self.device)
        return self._denoiser

    def extractor(self, name: str, weights: str | None = None):
        """Shared feature extractor; ``unet`` reuses the edit's denoiser."""
        key = (name, weights)
        if key not in self._extractors:
            if name == "unet" and weights is None:
                from anomsynth.analysis.unet_features import UNetFeatures

                self._extractors[key] = UNetFeatures(self.denoiser)
            else:
                from anomsynth.analysis.registry import load_features

                self._extractors[key] = load_features(name, weights, self.device)
        return self._extractors[key]

    def analyzer(self, config: AnalyzerConfig) -> Analyzer:
        key = config_key(config)
        if key not in self._analyzers:
            config = dataclasses.replace(config, device=str(self.device))
            extractor = self.extractor(config.features, config.weights) if config.features in ("unet",) else None
            self._analyzers[key] = Analyzer(config, extractor=extractor)
        return self._analyzers[key]

    def detector(self, edit: EditConfig, analysis: AnalyzerConfig):
        from anomsynth.pipeline import Detector, DetectorConfig

        key = config_key(edit) + config_key(analysis)
        if key not in self._detectors:
            config = DetectorConfig(model=self.spec["model"], edit=edit, analysis=analysis, device=self.device)
            self._detectors[key] = Detector(config, denoiser=self.denoiser, analyzer=self.analyzer(analysis))
        return self._detectors[key]

    def baseline(self, method: Method):
        if method.name not in self._baselines:
            from anomsynth.eval.baselines import FeatureMapBaseline

            estimator = self.spec["baselines"][method.name]
            o = method.baseline_options
            self._baselines[method.name] = FeatureMapBaseline(
                estimator, self.extractor(o.get("features", "unet"), o.get("weights")),
                segments=o.get("segments", self.analysis_base.segments),
                superpixels=o.get("superpixels", self.analysis_base.superpixels),
                min_segment_area=o.get("min_segment_area", self.analysis_base.min_segment_area))
        return self._baselines[method.name]

    def process(self, index: int, item: Item, method_names: list[str], known_edits: dict | None = None) -> dict:
        """Maps of ``method_names`` for evaluation image ``index`` (its seed is seed + index).

        ``known_edits``: {edit key: (3, h, w) float32 array} from the cache. Returns a dict with
        the label, the maps, per-method timings and the edits made here.
        """
        from anomsynth.analysis.segments import segment_mean

        image, label = self.source.load(Item(*item) if not isinstance(item, Item) else item)
        seed = int(self.spec["seed"]) + int(index)
        by_name = {m.name: m for m in self.methods}
        edits = {k: torch.from_numpy(np.asarray(v)) for k, v in (known_edits or {}).items()}
        new_edits, raws, maps, timings = {}, {}, {}, {}
        for name in method_names:
            method = by_name[name]
            started = time.perf_counter()
            if method.is_baseline:
                maps[name] = self.baseline(method).anomaly_map(image)
                timings[name] = {"edit": 0.0, "analysis": time.perf_counter() - started}
                continue
            edit = method.edit_config(self.edit_base)
            analysis = method.analysis_config(self.analysis_base)
            ekey = config_key(edit)
            raw_key = (ekey, config_key(dataclasses.replace(analysis, segments="none")))
            edit_seconds = 0.0
            if ekey not in edits:  # the whole pipeline, once per edit setting
                detection = self.detector(edit, analysis).detect(image, seed=seed)
                edits[ekey] = detection.edited_model
                new_edits[ekey] = detection.edited_model.numpy().astype(np.float32)
                edit_seconds = detection.timings["edit"]
                self._edit_seconds = getattr(self, "_edit_seconds", {})
                self._edit_seconds[ekey] = edit_seconds
                result_map, raw = detection.anomaly, detection.analysis.raw_score
                analysis_seconds = detection.timings["analysis"]
            else:
                edit_seconds = getattr(self, "_edit_seconds", {}).get(ekey, float("nan"))
                analyzer = self.analyzer(analysis)
                t0 = time.perf_counter()
                if raw_key in raws:  # same analysis up to the segments: reuse the raw score
                    raw = raws[raw_key]
                    result_map = segment_mean(raw, analyzer.segments(image)).astype(np.float32)
                else:
                    result = analyzer(image, edits[ekey])
                    result_map, raw = result.anomaly, result.raw_score
                analysis_seconds = time.perf_counter() - t0
            raws[raw_key] = raw
            maps[name] = np.nan_to_num(np.asarray(result_map, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
            timings[name] = {"edit": float(edit_seconds), "analysis": float(analysis_seconds), "edit_key": ekey}
        return {"index": int(index), "name": item[0] if not isinstance(item, Item) else item.name,
                "label": label.astype(np.uint8), "maps": maps, "timings": timings, "edits": new_edits}


class EngineActor:
    """Ray actor wrapper of :class:`Engine` (one per worker)."""

    def __init__(self, spec: dict):
        self.engine = Engine(spec)

    def process(self, index, item, method_names, known_edits=None):
        return self.engine.process(index, item, method_names, known_edits)


# ------------------------------------------------------------------------------------------
# The cache


class Cache:
    def __init__(self, out: Path):
        self.out = Path(out)

    def label_path(self, name: str) -> Path:
        return self.out / "cache" / "labels" / f"{name}.npy"

    def edit_path(self, key: str, name: str) -> Path:
        return self.out / "cache" / "edits" / key / f"{name}.npy"

    def map_path(self, method: Method, name: str) -> Path:
        return self.out / "cache" / "maps" / method.folder / f"{name}.npz"

    def has_map(self, method: Method, name: str) -> bool:
        return self.map_path(method, name).is_file()

    @staticmethod
    def _atomic_save(path: Path, writer) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as f:
            writer(f)
        os.replace(tmp, path)

    def write(self, result: dict, methods: dict[str, Method]) -> None:
        name = result["name"]
        self._atomic_save(self.label_path(name), lambda f: np.save(f, result["label"]))
        for key, edited in result["edits"].items():
            self._atomic_save(self.edit_path(key, name), lambda f, e=edited: np.save(f, e))
        for method_name, anomaly in result["maps"].items():
            t = result["timings"][method_name]
            meta = json.dumps({"min": float(anomaly.min()), "max": float(anomaly.max()),
                               "edit_s": t["edit"], "analysis_s": t["analysis"], "edit_key": t.get("edit_key")})
            self._atomic_save(self.map_path(methods[method_name], name),
                              lambda f, a=anomaly, m=meta: np.savez_compressed(f, anomaly=a, meta=np.array(m)))

    def load_map(self, method: Method, name: str) -> tuple[np.ndarray, dict]:
        with np.load(self.map_path(method, name)) as data:
            return data["anomaly"].astype(np.float32), json.loads(str(data["meta"]))

    def load_meta(self, method: Method, name: str) -> dict:
        with np.load(self.map_path(method, name)) as data:
            return json.loads(str(data["meta"]))

    def load_label(self, name: str) -> np.ndarray:
        return np.load(self.label_path(name)).astype(np.int64)

    def known_edits(self, keys, name: str) -> dict:
        found = {}
        for key in keys:
            path = self.edit_path(key, name)
            if path.is_file():
                found[key] = np.load(path)
        return found


# ------------------------------------------------------------------------------------------
# Preparation: settings check, items, class weights, baseline fits


def _check_run_file(out: Path, fingerprint: dict) -> None:
    path = out / "run.json"
    if path.is_file():
        old = json.loads(path.read_text())
        diff = sorted(k for k in set(old) | set(fingerprint) if old.get(k) != fingerprint.get(k))
        if diff:
            raise AnomsynthError(f"{out} holds results made with other settings ({', '.join(diff)} differ); "
                                 "use a new output folder or the same settings")
    else:
        path.write_text(json.dumps(fingerprint, indent=1))


def load_items(config: EvalConfig, out: Path) -> list[Item]:
    path = out / "items.json"
    if path.is_file():
        return [Item(**d) for d in json.loads(path.read_text())]
    items = config.source().eval_items(progress=config.progress)
    if not items:
        raise AnomsynthError(f"no evaluation images found in {config.root} ({config.dataset}, subset {config.subset})")
    path.write_text(json.dumps([dataclasses.asdict(i) for i in items], indent=0))
    return items


def load_class_frequencies(config: EvalConfig, out: Path) -> dict:
    path = out / "class_frequencies.json"
    if path.is_file():
        return json.loads(path.read_text())
    data = class_pixel_counts(config.source(), config.weight_frames, progress=config.progress)
    path.write_text(json.dumps(data))
    return data


def fit_baselines(config: EvalConfig, methods: list[Method], engine: Engine) -> dict[str, object]:
    """Fit every baseline method on ID training images -> {method name: fitted estimator}.

    The estimators stay in memory (Ray hands them to its workers); nothing is pickled to disk. A
    resumed run fits them again, to the same result (fixed seeds), and reuses its cached maps.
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


# ------------------------------------------------------------------------------------------
# Running


def _engine_spec(config: EvalConfig, method_names: list[str], baselines: dict) -> dict:
    return {"source": {"kind": config.dataset, "root": config.root, "subset": config.subset, "split": config.split,
                       "include_water": config.include_water},
            "methods": method_names, "edit": dataclasses.asdict(config.edit),
            "analysis": {k: v for k, v in dataclasses.asdict(config.analysis).items() if k != "sam_settings"}
            | {"sam_settings": config.analysis.sam_settings},
            "model": config.model, "device": config.device, "seed": config.seed, "baselines": baselines}


def _ray_results(config: EvalConfig, spec: dict, tasks: list[tuple]):
    """Yield results of ``tasks`` computed by Ray actors (started here, shut down at the end)."""
    import ray
    from ray.util import ActorPool

    package_root = str(Path(__file__).resolve().parents[2])
    threads = config.threads_per_worker or torch.get_num_threads()
    env = {"OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads),
           "PYTHONPATH": os.pathsep.join(p for p in (package_root, os.environ.get("PYTHONPATH")) if p)}
    for key in ("HF_HUB_OFFLINE", "HF_HOME", "TQDM_DISABLE"):
        if key in os.environ:
            env[key] = os.environ[key]
    started_here = not ray.is_initialized()
    if started_here:
        kwargs = dict(include_dashboard=False, log_to_driver=False, configure_logging=False,
                      runtime_env={"env_vars": env})
        if config.ray_address:
            ray.init(address=config.ray_address, **kwargs)
        else:
            ray.init(num_cpus=config.workers, num_gpus=None, **kwargs)
    try:
        Actor = ray.remote(num_cpus=1, num_gpus=config.gpus_per_worker or 0)(EngineActor)
        actors = [Actor.remote(spec) for _ in range(config.workers)]
        pool = ActorPool(actors)
        yield from pool.map_unordered(lambda actor, task: actor.process.remote(*task), tasks)
    finally:
        if started_here:
            ray.shutdown()


def run(config: EvalConfig) -> dict:
    """Run (or resume) an evaluation and write the report; returns the results dict."""
    from tqdm.auto import tqdm

    from anomsynth.eval.report import write_report

    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    if config.workers < 1:
        raise AnomsynthError(f"workers must be >= 1, got {config.workers}")
    methods = resolve_all(config.methods)
    _check_run_file(out, config.fingerprint())
    all_items = load_items(config, out)
    chosen = evenly_spaced(list(enumerate(all_items)), config.n)
    frequencies = load_class_frequencies(config, out)
    names = [m.name for m in methods]
    local = Engine(_engine_spec(config, names, {}))
    baselines = fit_baselines(config, methods, local)
    spec = _engine_spec(config, names, baselines)
    by_name = {m.name: m for m in methods}
    cache = Cache(out)
    edit_keys = sorted({config_key(m.edit_config(config.edit)) for m in methods if not m.is_baseline})
    tasks = []
    for index, item in chosen:
        todo = [m.name for m in methods if not cache.has_map(m, item.name)]
        if todo or not cache.label_path(item.name).is_file():
            tasks.append((index, dataclasses.astuple(item), todo, cache.known_edits(edit_keys, item.name)))
    started = time.perf_counter()
    bar = tqdm(total=len(tasks), desc="eval", unit="img", disable=not config.progress)
    if tasks:
        if config.workers == 1 and not config.ray_address:
            engine = Engine(spec)
            engine._denoiser = local._denoiser  # already loaded for the baselines' features, if at all
            engine._extractors = local._extractors
            results = (engine.process(*task) for task in tasks)
        else:
            results = _ray_results(config, spec, tasks)
        for result in results:
            cache.write(result, by_name)
            bar.update()
    bar.close()
    wall = time.perf_counter() - started
    return write_report(config, methods, [item for _, item in chosen], frequencies, cache, wall_seconds=wall,
                        n_computed=len(tasks))


__all__ = ["EvalConfig", "Engine", "Cache", "run", "fit_baselines", "eval_analysis_base"]
