"""Process-wide settings that make CPU inference faster; applications opt in, the library never does.

``retain_freed_memory``: a forward pass allocates and frees tens of MB of activations. With
glibc's default, adaptive thresholds, freed memory at the top of the heap is handed back to the
kernel and large blocks are mmap()ed afresh, so a pass can fault the same pages in again. That
matters most in a young process, before glibc has raised its thresholds itself; eval.bench's
"fresh process" row measures the difference. Raising the thresholds keeps freed memory for reuse,
at the price of a process that holds on to up to ``trim_mb`` of free heap.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import functools

_M_TRIM_THRESHOLD = -1     # mallopt parameters (glibc malloc.h)
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_MAX_MB = 32  # glibc refuses larger values on 64-bit systems


@functools.lru_cache(maxsize=1)
def _mallopt():
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None)
    except OSError:
        return None
    return getattr(libc, "mallopt", None)


def retain_freed_memory(trim_mb: int = 1024, mmap_mb: int = MMAP_THRESHOLD_MAX_MB) -> bool:
    """Ask glibc to keep freed memory for reuse (both thresholds must be set: fixing only the trim
    threshold also freezes the mmap threshold at 128 KB, which is slower still). True when
    applied; False where the C library has no ``mallopt`` (not glibc) or refused the values."""
    mallopt = _mallopt()
    if mallopt is None or not 0 < mmap_mb <= MMAP_THRESHOLD_MAX_MB or trim_mb < mmap_mb:
        return False
    ok_mmap = mallopt(_M_MMAP_THRESHOLD, int(mmap_mb) << 20)
    ok_trim = mallopt(_M_TRIM_THRESHOLD, int(trim_mb) << 20)
    return bool(ok_mmap and ok_trim)
