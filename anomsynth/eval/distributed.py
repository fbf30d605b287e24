"""Scale-out with Ray: one :class:`~anomsynth.eval.engine.EngineActor` per worker.

Each actor loads the model once and receives images one by one (dynamic sharding); results
travel back to the driver, which alone writes the cache, so workers need no shared file system.
A local cluster is started unless ``config.ray_address`` names one; ``gpus_per_worker`` reserves
GPUs per actor.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from anomsynth.eval.engine import EngineActor


def ray_results(config, spec: dict, tasks: list[tuple]):
    """Yield :meth:`Engine.process` results of ``tasks`` computed by Ray actors (started here,
    shut down at the end when Ray was started here)."""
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


__all__ = ["ray_results"]
