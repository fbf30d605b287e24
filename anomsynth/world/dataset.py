"""Write procedural-world datasets in RUGD's layout, with clean twins and a manifest.

Scenes: ``world-train``, ``world-val``, ``world-test`` (no OOD pixel) and ``world-ood`` (each
frame with at least one anomaly of ``min_anomaly_pixels`` visible pixels). Clean twins of the
OOD frames: ``RUGD_clean-twins/world-ood/<name>.png`` (image) and
``RUGD_clean-twins/world-ood/annotations/<name>.png`` (colour label).
"""

from __future__ import annotations

import json
import multiprocessing
import time
import zlib
from pathlib import Path

import numpy as np
from PIL import Image

from anomsynth.data.classes import labels_to_colors
from anomsynth.data.rugd import ANNOTATIONS_DIR, COLORMAP_FILE, FRAMES_DIR, write_colormap
from anomsynth.errors import AnomsynthError
from anomsynth.world.scene import render_scene

CLEAN_TWINS_DIR = "RUGD_clean-twins"
MANIFEST = "world.json"
ID_SCENES = ("world-train", "world-val", "world-test")
OOD_SCENE = "world-ood"
MAX_ATTEMPTS = 50


def image_seed(seed: int, scene: str, index: int, attempt: int = 0) -> int:
    """A 63-bit seed from (dataset seed, scene, index, attempt); independent of worker count."""
    words = [int(seed) & 0xFFFFFFFF, zlib.crc32(scene.encode()), int(index), int(attempt)]
    low, high = (int(v) for v in np.random.SeedSequence(words).generate_state(2, np.uint32))
    return (high << 32 | low) & (2**63 - 1)


def write_frame(root: Path, scene: str, name: str, result) -> None:
    """A rendered :class:`Scene`'s image and colour label, and for ``world-ood`` its clean twin."""
    Image.fromarray(result.image).save(root / FRAMES_DIR / scene / name)
    Image.fromarray(labels_to_colors(result.label)).save(root / ANNOTATIONS_DIR / scene / name)
    if scene == OOD_SCENE:
        twins = root / CLEAN_TWINS_DIR / scene
        Image.fromarray(result.clean_image).save(twins / name)
        Image.fromarray(labels_to_colors(result.clean_label)).save(twins / "annotations" / name)


def prepare_folders(root: Path, scenes) -> None:
    """The RUGD-layout folders of ``scenes``, the clean twins' folder and the colormap file."""
    for scene in scenes:
        (root / FRAMES_DIR / scene).mkdir(parents=True, exist_ok=True)
        (root / ANNOTATIONS_DIR / scene).mkdir(parents=True, exist_ok=True)
    (root / CLEAN_TWINS_DIR / OOD_SCENE / "annotations").mkdir(parents=True, exist_ok=True)
    write_colormap(root / ANNOTATIONS_DIR / COLORMAP_FILE)


def render_job(job: tuple) -> dict:
    """Render one frame (retrying OOD frames until an anomaly is big enough) and write its files."""
    root, scene, index, seed, size, min_pixels = job
    root = Path(root)
    name = f"{scene}_{index:05d}.png"
    for attempt in range(MAX_ATTEMPTS):
        s = image_seed(seed, scene, index, attempt)
        if scene == OOD_SCENE:
            n = 1 + int(np.random.default_rng(s).choice(4, p=[0.4, 0.3, 0.2, 0.1]))
            result = render_scene(s, size, n_anomalies=n, allow_anomalies=True)
            if any(o["pixels"] >= min_pixels for o in result.objects):
                break
        else:
            n = 0
            result = render_scene(s, size, allow_anomalies=False)
            break
    else:
        raise AnomsynthError(f"no anomaly of {min_pixels} pixels in {MAX_ATTEMPTS} tries for {name}; "
                             "use a larger size or a smaller minimum")
    write_frame(root, scene, name, result)
    return {"scene": scene, "file": name, "seed": s, "n_anomalies": n, "attempts": attempt + 1,
            "objects": result.objects, "info": result.info}


def write_world_dataset(out_dir: str | Path, n_train: int, n_test: int, size: tuple[int, int] = (64, 80),
                        seed: int = 0, n_val: int | None = None, workers: int = 2, progress: bool = True,
                        min_anomaly_pixels: int = 30) -> dict:
    """Render and write the dataset; returns the summary that is also in ``world.json``.

    ``n_test`` frames go to ``world-test`` (ID) and as many to ``world-ood``.
    """
    if n_val is None:
        n_val = max(1, n_train // 20)
    for label, value in (("n_train", n_train), ("n_test", n_test), ("n_val", n_val)):
        if value < 0:
            raise AnomsynthError(f"{label} must be >= 0, got {value}")
    if workers < 1:
        raise AnomsynthError(f"workers must be >= 1, got {workers}")
    size = (int(size[0]), int(size[1]))
    root = Path(out_dir)
    counts = {"world-train": n_train, "world-val": n_val, "world-test": n_test, OOD_SCENE: n_test}
    prepare_folders(root, counts)

    jobs = [(str(root), scene, i, seed, size, min_anomaly_pixels) for scene, n in counts.items() for i in range(n)]
    started = time.perf_counter()
    records = list(run_jobs(render_job, jobs, workers, progress, "world"))
    seconds = time.perf_counter() - started
    summary = {
        "format": "anomsynth-world/1",
        "size": list(size),
        "seed": int(seed),
        "min_anomaly_pixels": int(min_anomaly_pixels),
        "scenes": counts,
        "splits": {"train": ["world-train"], "val": ["world-val"], "test": ["world-test", OOD_SCENE]},
        "clean_twins": {"images": f"{CLEAN_TWINS_DIR}/{OOD_SCENE}",
                        "annotations": f"{CLEAN_TWINS_DIR}/{OOD_SCENE}/annotations"},
        "n_images": len(records),
        "n_anomalies": sum(len(r["objects"]) for r in records),
        "seconds": round(seconds, 2),
        "images": records,
    }
    (root / MANIFEST).write_text(json.dumps(summary, indent=1))
    return summary


def run_jobs(render, jobs: list[tuple], workers: int, progress: bool, desc: str, max_chunk: int = 64):
    """Yield ``render(job)`` in job order, in ``workers`` processes when workers > 1 (``render``
    must be a module-level function, for the spawned processes)."""
    from tqdm import tqdm

    bar = tqdm(total=len(jobs), desc=desc, unit="img", disable=not progress)
    if workers == 1 or len(jobs) < 2:
        for job in jobs:
            yield render(job)
            bar.update()
    else:
        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            for record in pool.imap(render, jobs, chunksize=max(1, min(max_chunk, len(jobs) // (workers * 8)))):
                yield record
                bar.update()
    bar.close()
