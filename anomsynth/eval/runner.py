"""The evaluation run: images x methods -> cached anomaly maps -> report. Orchestration only.

Output folder ``OUT``::

    run.json                 settings the cached results depend on (checked on resume)
    items.json               the evaluation list (all candidates; ``--n`` picks evenly spaced)
    class_frequencies.json   training-set pixel and image counts per class -> weights
    cache/                   labels, edits, maps (:mod:`anomsynth.eval.cache`)
    results.json, table.md, pr_curves.png, failures/   (:mod:`anomsynth.eval.report`)

Every per-image result is written as soon as it exists, so an interrupted run resumes where it
stopped; a result depends only on (image, its seed, settings), never on which worker made it or
in which order, so 1 worker and K Ray workers give identical numbers. Seeds: image ``i`` of
``items.json`` is edited with seed ``seed + i``. The pieces: :mod:`~anomsynth.eval.config`
(settings), :mod:`~anomsynth.eval.engine` (maps of one image), :mod:`~anomsynth.eval.cache`,
:mod:`~anomsynth.eval.fitting` (baselines), :mod:`~anomsynth.eval.distributed` (Ray).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

from anomsynth.errors import AnomsynthError
from anomsynth.eval.cache import Cache
from anomsynth.eval.config import METRIC_VARIANTS, RUN_FORMAT, EvalConfig, eval_analysis_base
from anomsynth.eval.datasets import Item, class_pixel_counts, evenly_spaced
from anomsynth.eval.engine import Engine
from anomsynth.eval.fitting import fit_baselines
from anomsynth.eval.method_names import config_key, resolve_all, with_instruments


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
    """Pixel and image counts per class of the training set (cached; recounted when a cache
    from an older version lacks the image counts)."""
    path = out / "class_frequencies.json"
    if path.is_file():
        data = json.loads(path.read_text())
        if "image_counts" in data:
            return data
    data = class_pixel_counts(config.source(), config.weight_frames, progress=config.progress)
    path.write_text(json.dumps(data))
    return data


def engine_spec(config: EvalConfig, method_names: list[str], baselines: dict) -> dict:
    """What an :class:`Engine` (here or in a Ray worker) is built from: plain data."""
    return {"source": {"kind": config.dataset, "root": config.root, "subset": config.subset, "split": config.split,
                       "include_water": config.include_water},
            "methods": method_names, "edit": dataclasses.asdict(config.edit),
            "analysis": {k: v for k, v in dataclasses.asdict(config.analysis).items() if k != "sam_settings"}
            | {"sam_settings": config.analysis.sam_settings},
            "model": config.model, "device": config.device, "seed": config.seed, "baselines": baselines}


def _check(config: EvalConfig) -> None:
    if config.workers < 1:
        raise AnomsynthError(f"workers must be >= 1, got {config.workers}")
    if config.metric_variant not in METRIC_VARIANTS:
        raise AnomsynthError(f"unknown metric variant {config.metric_variant!r}; choose {' or '.join(METRIC_VARIANTS)}")
    for fpr in config.calibrated_fprs:
        if not 0.0 < fpr < 1.0:
            raise AnomsynthError(f"a calibrated false-positive rate is between 0 and 1, got {fpr:g}")
    if config.bootstrap < 0:
        raise AnomsynthError(f"bootstrap resamples must be >= 0, got {config.bootstrap}")


def run(config: EvalConfig) -> dict:
    """Run (or resume) an evaluation and write the report; returns the results dict."""
    from tqdm.auto import tqdm

    from anomsynth.eval.distributed import ray_results
    from anomsynth.eval.report import write_report

    _check(config)
    methods = with_instruments(resolve_all(config.methods), config.samples, config.anytime)
    oracles = [m.name for m in methods if m.is_oracle]
    if oracles and config.dataset != "world":
        raise AnomsynthError(f"{', '.join(oracles)} needs the clean twins that only world datasets have, "
                             f"not {config.dataset}")
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    _check_run_file(out, config.fingerprint())
    all_items = load_items(config, out)
    chosen = evenly_spaced(list(enumerate(all_items)), config.n)
    frequencies = load_class_frequencies(config, out)
    names = [m.name for m in methods]
    local = Engine(engine_spec(config, names, {}))
    baselines = fit_baselines(config, methods, local)
    spec = engine_spec(config, names, baselines)
    by_name = {m.name: m for m in methods}
    cache = Cache(out)
    edit_keys = sorted({config_key(m.edit_config(config.edit)) for m in methods if not (m.is_baseline or m.is_oracle)})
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
            results = ray_results(config, spec, tasks)
        for result in results:
            cache.write(result, by_name)
            bar.update()
    bar.close()
    wall = time.perf_counter() - started
    return write_report(config, methods, [item for _, item in chosen], frequencies, cache, wall_seconds=wall,
                        n_computed=len(tasks))


__all__ = ["EvalConfig", "Engine", "Cache", "run", "fit_baselines", "eval_analysis_base", "engine_spec",
           "load_items", "load_class_frequencies", "RUN_FORMAT"]
