"""The page's pictures as PNG files, each written once under a name of its own.

Gradio writes a picture returned as an array into its cache under the hash of its bytes, with a
plain ``write_bytes``: two requests that return the same picture (two visitors' perfect edits of
one example, equal colourbars) rewrite the file while the server is sending it, and the response
ends short of its Content-Length (``h11 LocalProtocolError: Too little data for declared
Content-Length``; the browser's ``ERR_CONTENT_LENGTH_MISMATCH``). A picture handed over as a file
is copied into the cache under a temporary name and renamed into place, never rewritten, so the
handlers' arrays become files here first (:func:`as_files`).
"""

from __future__ import annotations

import io
import os
import tempfile
import threading
import time
import uuid
from pathlib import Path

import numpy as np
from PIL import Image

MAX_AGE_S = 900.0  # Gradio has its own copy long before this


class PictureFiles:
    """PNG files of pictures in one folder; files older than ``max_age_s`` are deleted now and then."""

    def __init__(self, folder: str | Path | None = None, max_age_s: float = MAX_AGE_S):
        self.folder = Path(folder or tempfile.mkdtemp(prefix="anomsynth-pictures-"))
        self.folder.mkdir(parents=True, exist_ok=True)
        self.max_age_s = max_age_s
        self._lock = threading.Lock()
        self._saved = 0

    def save(self, picture: np.ndarray) -> str:
        """``(H, W, 3|4)`` or ``(H, W)`` uint8 -> the path of a new PNG file holding it."""
        buffer = io.BytesIO()
        Image.fromarray(np.ascontiguousarray(picture)).save(buffer, format="PNG", compress_level=1)
        path = self.folder / f"{uuid.uuid4().hex}.png"
        staging = path.with_suffix(".part")
        staging.write_bytes(buffer.getvalue())
        os.replace(staging, path)
        with self._lock:
            self._saved += 1
            prune = self._saved % 200 == 0
        if prune:
            self.prune()
        return str(path)

    def prune(self) -> int:
        """Delete the files older than ``max_age_s``; returns how many."""
        cutoff, removed = time.time() - self.max_age_s, 0
        for path in self.folder.glob("*.png"):
            try:
                if path.stat().st_mtime < cutoff:
                    path.unlink()
                    removed += 1
            except OSError:
                pass
        return removed


def _is_picture(value) -> bool:
    return isinstance(value, np.ndarray) and value.dtype == np.uint8 and value.ndim in (2, 3)


def as_files(updates: dict, files: PictureFiles, pictures: set[str]) -> dict:
    """``updates`` with every picture of the outputs named in ``pictures`` (an array, or the
    ``value`` of a ``gr.update``) replaced by its PNG file's path."""
    out = {}
    for name, value in updates.items():
        if name in pictures and _is_picture(value):
            value = files.save(value)
        elif name in pictures and isinstance(value, dict) and _is_picture(value.get("value")):
            value = {**value, "value": files.save(value["value"])}
        out[name] = value
    return out
