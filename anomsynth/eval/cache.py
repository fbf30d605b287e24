"""The on-disk cache of an evaluation run: labels, edits (with their edit time), maps.

Layout under ``OUT/cache``::

    labels/<image>.npy             uint8 class ids (H, W)
    edits/<key>/<image>.npy        edited images at the model's size, float32 (N, 3, h, w), N samples
    edits/<key>/<image>.json       {"seconds": edit time} (so a resumed run still knows it)
    maps/<method>/<image>.npz      anomaly (H, W) float32, raw (H, W) float32 = the score before
                                   the segment mean (detector methods), meta: min/max + timings
                                   (+ seeds of --samples maps, steps done of --anytime maps)

Every file is written atomically (temporary name, then rename).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from anomsynth.eval.methods import Method

INSTRUMENT_META = ("seeds", "steps_done", "total_steps", "t")  # kept in a map's meta (eval --samples / --anytime)


def atomic_save(path: Path, writer) -> None:
    """Write ``path`` through ``writer(file)`` under a temporary name, then rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        writer(f)
    os.replace(tmp, path)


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

    def write(self, result: dict, methods: dict[str, Method]) -> None:
        """Store one :meth:`Engine.process` result."""
        name = result["name"]
        atomic_save(self.label_path(name), lambda f: np.save(f, result["label"]))
        for key, edited in result["edits"].items():
            atomic_save(self.edit_path(key, name), lambda f, e=edited: np.save(f, e))
            seconds = result.get("edit_seconds", {}).get(key)
            if seconds is not None:
                text = json.dumps({"seconds": float(seconds)}).encode()
                atomic_save(self.edit_path(key, name).with_suffix(".json"), lambda f, t=text: f.write(t))
        raws = result.get("raws", {})
        for method_name, anomaly in result["maps"].items():
            t = result["timings"][method_name]
            meta = json.dumps({"min": float(anomaly.min()), "max": float(anomaly.max()),
                               "edit_s": t["edit"], "analysis_s": t["analysis"], "edit_key": t.get("edit_key"),
                               **{k: t[k] for k in INSTRUMENT_META if k in t}})
            arrays = {"anomaly": anomaly, "meta": np.array(meta)}
            if raws.get(method_name) is not None:
                arrays["raw"] = np.asarray(raws[method_name], np.float32)
            atomic_save(self.map_path(methods[method_name], name), lambda f, a=arrays: np.savez_compressed(f, **a))

    def load_map(self, method: Method, name: str) -> tuple[np.ndarray, dict]:
        with np.load(self.map_path(method, name)) as data:
            return data["anomaly"].astype(np.float32), json.loads(str(data["meta"]))

    def load_raw(self, method: Method, name: str) -> np.ndarray | None:
        """The score before the segment mean, or None (baselines, caches of older versions)."""
        with np.load(self.map_path(method, name)) as data:
            return data["raw"].astype(np.float32) if "raw" in data.files else None

    def load_meta(self, method: Method, name: str) -> dict:
        with np.load(self.map_path(method, name)) as data:
            return json.loads(str(data["meta"]))

    def load_label(self, name: str) -> np.ndarray:
        return np.load(self.label_path(name)).astype(np.int64)

    def load_edit(self, key: str, name: str) -> np.ndarray | None:
        """(N, 3, h, w) every sample's edit (a (3, h, w) file from an older run: N = 1)."""
        path = self.edit_path(key, name)
        if not path.is_file():
            return None
        edited = np.load(path)
        return edited[None] if edited.ndim == 3 else edited

    def edit_seconds(self, key: str, name: str) -> float | None:
        path = self.edit_path(key, name).with_suffix(".json")
        return float(json.loads(path.read_text())["seconds"]) if path.is_file() else None

    def known_edits(self, keys, name: str) -> dict:
        """{edit key: {"edited": (N, 3, h, w) float32, "seconds": edit time or None}} of cached edits."""
        found = {}
        for key in keys:
            edited = self.load_edit(key, name)
            if edited is not None:
                found[key] = {"edited": edited, "seconds": self.edit_seconds(key, name)}
        return found


__all__ = ["Cache", "atomic_save"]
