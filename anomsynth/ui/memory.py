"""Keeping the server's resident memory flat over many runs (glibc's allocator; a no-op elsewhere).

Each run allocates and frees hundreds of MB of NumPy/PyTorch buffers from worker threads. glibc
gives every thread that allocates its own arena (up to 8 per core) and returns freed pages to
the system only from the top of a heap, so the resident size creeps up run after run although
nothing is kept. :func:`limit_arenas` caps the arenas (``M_ARENA_MAX``, as the
``MALLOC_ARENA_MAX`` environment variable does before start-up); :func:`release` hands free
pages back after a run (``malloc_trim``). ``benchmarks/bench_app_soak.py`` measures the effect.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os

log = logging.getLogger("anomsynth.app")
M_ARENA_MAX = -8  # glibc's mallopt parameter number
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
    """Cap glibc's malloc arenas (default ``$MALLOC_ARENA_MAX`` or 2); True where it took effect."""
    libc = _glibc()
    if libc is None:
        return False
    arenas = int(arenas or os.environ.get("MALLOC_ARENA_MAX", "2"))
    return bool(libc.mallopt(M_ARENA_MAX, arenas))


def release() -> None:
    """Return the allocator's free pages to the system (after a run; cheap: a few ms)."""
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
