"""Write the novel-anomaly set: two world-layout datasets, ``novel-val`` and ``novel-test``.

Each split is its own root in the world's RUGD layout, so that the world readers
(:class:`anomsynth.data.world.WorldDataset`, ``eval --dataset world --root OUTDIR/novel-test``)
read it unchanged::

    OUTDIR/novel.json                                            summary of both splits
    OUTDIR/<split>/RUGD_frames-with-annotations/world-ood/       frames with novel objects
    OUTDIR/<split>/RUGD_frames-with-annotations/world-train/     ID frames (class frequencies, baseline fits)
    OUTDIR/<split>/RUGD_annotations/...                          colour labels + colormap
    OUTDIR/<split>/RUGD_clean-twins/world-ood/[annotations/]     clean twins
    OUTDIR/<split>/world.json                                    manifest (novel kind of every object)

Seeds (:func:`~anomsynth.world.dataset.image_seed`): frame ``i`` of split ``S`` draws its number of
objects (1-3) from ``image_seed(seed, S + "/count", i)`` and takes that many kinds from a stream
of shuffled rounds of all kinds (``image_seed(seed, S + "/kinds", 0)``), so every kind appears
about equally often and a longer split extends a shorter one; kinds stay fixed across retries
(retries do not favour easy kinds). Its scene is ``image_seed(seed, S, i, attempt)``; the ID frames use
``image_seed(seed, "novel-id", i)`` and are the same in both splits. The split name is hashed into
every seed (streams differ from each other and from the world's ``world-*`` scenes, so no novel
background is a training image of a world dataset); the writer checks that no scene seed repeats
across val, test and the ID frames.
"""

from __future__ import annotations

import json
import time
from collections import Counter
from pathlib import Path

import numpy as np

from anomsynth.errors import AnomsynthError
from anomsynth.world.dataset import (
    CLEAN_TWINS_DIR,
    MANIFEST,
    OOD_SCENE,
    image_seed,
    prepare_folders,
    run_jobs,
    write_frame,
)
from anomsynth.world.novel import COUNT_WEIGHTS, NOVEL_KINDS, render_novel_scene
from anomsynth.world.scene import render_scene

SPLITS = ("novel-val", "novel-test")
ID_SCENE, ID_STREAM = "world-train", "novel-id"
SUMMARY = "novel.json"
MAX_ATTEMPTS = 60
MAX_FRACTION = 0.25  # no object covers more than this fraction of the frame
REFERENCE_AREA = 64 * 80


def default_min_pixels(size: tuple[int, int]) -> int:
    """Smallest object: 20 px at 64x80, scaled with the frame area (at least 4 px)."""
    return max(4, round(20 * size[0] * size[1] / REFERENCE_AREA))


def accept(objects: list[dict], n_laid_out: int, min_pixels: int) -> bool:
    """Every object laid out shows with at least ``min_pixels`` and at most MAX_FRACTION of the frame."""
    return len(objects) == n_laid_out and all(min_pixels <= o["pixels"] and o["fraction"] <= MAX_FRACTION
                                              for o in objects)


def split_kinds(seed: int, split: str, n: int) -> list[list[str]]:
    """The kinds of frames 0..n-1 of ``split``: 1-3 each, from shuffled rounds of NOVEL_KINDS."""
    counts = [1 + int(np.random.default_rng(image_seed(seed, f"{split}/count", i)).choice(3, p=COUNT_WEIGHTS))
              for i in range(n)]
    order_rng = np.random.default_rng(image_seed(seed, f"{split}/kinds", 0))
    stream: list[str] = []
    while len(stream) < sum(counts):
        stream += [NOVEL_KINDS[k] for k in order_rng.permutation(len(NOVEL_KINDS))]
    starts = np.concatenate([[0], np.cumsum(counts)])
    return [stream[starts[i]:starts[i + 1]] for i in range(n)]


def render_job(job: tuple) -> dict:
    """Render one frame (retrying a novel frame until its objects are accepted) and write its files."""
    root, split, scene, index, seed, size, min_pixels, kinds = job
    root = Path(root)
    name = f"{split if scene == OOD_SCENE else ID_STREAM}_{index:05d}.png"
    if scene == ID_SCENE:
        attempt, s = 0, image_seed(seed, ID_STREAM, index)
        result = render_scene(s, size, allow_anomalies=False)
    else:
        for attempt in range(MAX_ATTEMPTS):
            s = image_seed(seed, split, index, attempt)
            result = render_novel_scene(s, size, kinds)
            if accept(result.objects, result.info["n_laid_out"], min_pixels):
                break
        else:
            raise AnomsynthError(f"no frame with every novel object of {min_pixels}..{MAX_FRACTION:.0%} pixels in "
                                 f"{MAX_ATTEMPTS} tries for {split}/{name}; use a larger size or a smaller minimum")
    write_frame(root, scene, name, result)
    return {"scene": scene, "file": name, "seed": s, "n_anomalies": len(result.objects) if scene == OOD_SCENE else 0,
            "attempts": attempt + 1, "objects": result.objects if scene == OOD_SCENE else [], "info": result.info}


def split_manifest(split: str, records: list[dict], size, seed: int, min_pixels: int, n_id: int) -> dict:
    novel = [r for r in records if r["scene"] == OOD_SCENE]
    objects = [o for r in novel for o in r["objects"]]
    return {
        "format": "anomsynth-novel/1",
        "split": split,
        "size": list(size),
        "seed": int(seed),
        "seed_scheme": f"objects per frame image_seed(seed, '{split}/count', index); kinds: shuffled rounds from "
                       f"image_seed(seed, '{split}/kinds', 0); scene image_seed(seed, {split!r}, index, attempt); "
                       f"ID frames image_seed(seed, {ID_STREAM!r}, index)",
        "min_object_pixels": int(min_pixels),
        "max_object_fraction": MAX_FRACTION,
        "scenes": {ID_SCENE: n_id, OOD_SCENE: len(novel)},
        "splits": {"train": [ID_SCENE], "test": [OOD_SCENE]},
        "clean_twins": {"images": f"{CLEAN_TWINS_DIR}/{OOD_SCENE}",
                        "annotations": f"{CLEAN_TWINS_DIR}/{OOD_SCENE}/annotations"},
        "kinds": list(NOVEL_KINDS),
        "n_images": len(records),
        "n_anomalies": len(objects),
        "objects_per_kind": dict(sorted(Counter(o["novel_kind"] for o in objects).items())),
        "objects_per_look": dict(sorted(Counter(o["look"] for o in objects).items())),
        "images": records,
    }


def write_novel_dataset(out_dir: str | Path, n_val: int, n_test: int, size: tuple[int, int] = (64, 80),
                        seed: int = 0, n_id: int = 200, workers: int = 2, min_object_pixels: int | None = None,
                        progress: bool = True) -> dict:
    """Render and write both splits; returns the summary that is also in ``OUTDIR/novel.json``."""
    counts = {"novel-val": n_val, "novel-test": n_test}
    for label, value in (("n_val", n_val), ("n_test", n_test), ("n_id", n_id)):
        if value < 0:
            raise AnomsynthError(f"{label} must be >= 0, got {value}")
    if workers < 1:
        raise AnomsynthError(f"workers must be >= 1, got {workers}")
    size = (int(size[0]), int(size[1]))
    min_pixels = default_min_pixels(size) if min_object_pixels is None else int(min_object_pixels)
    if min_pixels < 1:
        raise AnomsynthError(f"min_object_pixels must be >= 1, got {min_pixels}")
    out = Path(out_dir)
    jobs = []
    for split in SPLITS:
        prepare_folders(out / split, (ID_SCENE, OOD_SCENE))
        jobs += [(str(out / split), split, ID_SCENE, i, seed, size, min_pixels, []) for i in range(n_id)]
        jobs += [(str(out / split), split, OOD_SCENE, i, seed, size, min_pixels, kinds)
                 for i, kinds in enumerate(split_kinds(seed, split, counts[split]))]
    started = time.perf_counter()
    records = list(run_jobs(render_job, jobs, workers, progress, "novel", max_chunk=32))
    seconds = time.perf_counter() - started
    check_disjoint(records)
    summary = {"format": "anomsynth-novel/1", "size": list(size), "seed": int(seed), "kinds": list(NOVEL_KINDS),
               "seconds": round(seconds, 2), "splits": {}}
    for split in SPLITS:
        mine = [r for r, job in zip(records, jobs) if job[1] == split]
        manifest = split_manifest(split, mine, size, seed, min_pixels, n_id)
        (out / split / MANIFEST).write_text(json.dumps(manifest, indent=1))
        summary["splits"][split] = {k: manifest[k] for k in ("scenes", "n_anomalies", "objects_per_kind",
                                                             "objects_per_look", "seed_scheme")}
    (out / SUMMARY).write_text(json.dumps(summary, indent=1))
    return summary


def check_disjoint(records: list[dict]) -> None:
    """AnomsynthError if a novel scene seed repeats within or across splits or matches an ID frame's."""
    novel = [r["seed"] for r in records if r["scene"] == OOD_SCENE]
    id_seeds = {r["seed"] for r in records if r["scene"] == ID_SCENE}
    if len(set(novel)) != len(novel) or id_seeds & set(novel):
        raise AnomsynthError("scene seeds repeat across the novel splits; choose another --seed")
