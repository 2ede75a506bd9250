"""Keep freed heap memory in the process for the next frame instead of handing it back to the OS.

A streaming forward pass frees and re-allocates the same few-MB activation buffers every frame. glibc's malloc
serves blocks above its mmap threshold with fresh mmaps and trims the heap top above 128 KiB, so each frame pays
the page faults of touching that memory again; in `harvest segment`'s stream this measured about 2.5 ms per
640x480 frame at batch 1 on the 2-core developer machine (48.0 -> 45.5 ms; separate processes, since the setting
cannot be undone in one: benchmarks/segment_bench.py with and without --default-malloc), the bare forward
unchanged. Blocks above 32 MiB (glibc's ceiling for the threshold) are still mmapped. Raising both thresholds makes the buffers come back from the heap already mapped. The price is a
process that holds on to its peak heap until it exits, which suits a batch command.
"""

from __future__ import annotations

import ctypes
import os
import platform

_M_TRIM_THRESHOLD = -1  # glibc mallopt parameter numbers (malloc.h)
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_BYTES = 32 * 1024 * 1024  # glibc's largest allowed value on 64-bit
TRIM_THRESHOLD_BYTES = 1024 * 1024 * 1024
_ENV_VARS = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_", "MALLOC_MMAP_MAX_")
_PRELOADED_ALLOCATORS = ("jemalloc", "tcmalloc", "mimalloc")

_applied: bool | None = None


def retain_freed_memory() -> bool:
    """Raise glibc's mmap and trim thresholds for this process (once); True when in force. Does nothing (False)
    off glibc, under a preloaded allocator, or where the user tunes malloc (its environment variables or
    GLIBC_TUNABLES). Both are set together: setting either alone turns off glibc's adaptive threshold and
    measured slower than the default."""
    global _applied
    if _applied is not None:
        return _applied
    _applied = False
    if any(v in os.environ for v in _ENV_VARS) or "glibc.malloc" in os.environ.get("GLIBC_TUNABLES", ""):
        return False
    if any(a in os.environ.get("LD_PRELOAD", "") for a in _PRELOADED_ALLOCATORS):
        return False
    if platform.libc_ver()[0] != "glibc":  # musl, macOS, Windows
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt  # the process's own libc: no library search
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    _applied = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(
        mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))
    return _applied
