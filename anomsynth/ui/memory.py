"""Keeping the server's resident memory flat over many runs (glibc's allocator; a no-op elsewhere).

Each run allocates and frees hundreds of MB of NumPy/PyTorch buffers from worker threads. glibc
gives every thread that allocates its own arena (up to 8 per core) and returns freed pages to
the system only from the top of a heap, so the resident size creeps up run after run although
nothing is kept. :func:`limit_arenas` caps the arenas at 4 (``M_ARENA_MAX``, as the
``MALLOC_ARENA_MAX`` environment variable does before start-up, which also overrides the 4):
on a 2-core CPU, 50 runs from 10 clients grew the resident size by 34 % with glibc's own limit
and by 1.6 % with 4, and a cap of 2 made every run's detect about 8 % slower than the library's
(``benchmarks/bench_app.py``, ``benchmarks/bench_app_soak.py``). :func:`release` hands free
pages back (``malloc_trim``). Handing them back costs the next run the time to fetch them again
(the default detect ran up to about 10 % slower after it), so :class:`IdleTrimmer` does it only
once the server has been quiet for a while, not between a visitor's runs.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import threading

log = logging.getLogger("anomsynth.app")
M_ARENA_MAX = -8  # glibc's mallopt parameter number
DEFAULT_ARENAS = 4  # fast as glibc's own limit, flat as a cap of 2 (the module's docstring)
_libc = None


def _glibc():
    global _libc
    if _libc is None:
        try:
            _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            _libc.malloc_trim  # noqa: B018 (glibc only: raises AttributeError elsewhere)
        except (OSError, AttributeError):
            _libc = False
    return _libc or None


def limit_arenas(arenas: int | None = None) -> bool:
    """Cap glibc's malloc arenas (default ``$MALLOC_ARENA_MAX`` or DEFAULT_ARENAS); True where it took effect."""
    libc = _glibc()
    if libc is None:
        return False
    arenas = int(arenas or os.environ.get("MALLOC_ARENA_MAX", DEFAULT_ARENAS))
    return bool(libc.mallopt(M_ARENA_MAX, arenas))


def release() -> None:
    """Return the allocator's free pages to the system (a few ms; the next allocations fetch them again)."""
    libc = _glibc()
    if libc is not None:
        libc.malloc_trim(0)


def resident_mb() -> float:
    """This process's resident set size in MB (Linux; 0 where /proc is missing)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return 0.0


class IdleTrimmer:
    """Calls :func:`release` once after each stretch of work, when no visitor's run has held a
    model for ``quiet_s`` seconds (``pool``: the app's
    :class:`~anomsynth.ui.model_pool.ModelPool`; its ``returned`` count says work was done)."""

    def __init__(self, pool, quiet_s: float = 30.0):
        self.pool, self.quiet_s, self.trims = pool, quiet_s, 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._work, name="anomsynth-trim", daemon=True)
        self._thread.start()

    def _work(self) -> None:
        done = self.pool.returned
        while not self._stop.is_set():
            if self.pool.returned == done:  # nothing ran since the last trim
                self._stop.wait(1.0)
                continue
            if self.pool.wait_until_idle(timeout=1.0, quiet_s=self.quiet_s):
                done = self.pool.returned
                release()
                self.trims += 1

    def stop(self) -> None:
        self._stop.set()
