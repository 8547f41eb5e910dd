"""The process's heap: keep freed blocks for reuse instead of handing them back to the kernel.

A compiled step allocates its outputs afresh every call (tens of MB at E = 1024). glibc returns such blocks
to the kernel (mmap above its threshold, heap trimming below), so every step page-faults them in again.
Raising the thresholds keeps them in the heap (measured by `python scripts/heap_faults.py`; figures in
docs/benchmarks.md); the cost is that freed memory stays with the process, and a process that also
trains fragments its heap for good (envs/atc_env.py applies it to large batches only, RETAIN_MIN_ENVS).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc mallopt parameters (malloc.h)
MMAP_THRESHOLD = 256 << 20  # blocks below this come from the heap
TRIM_THRESHOLD = 512 << 20  # free memory kept at the top of the heap before returning it


@functools.cache
def retain_freed_memory() -> bool:
    """Once per process; True where glibc took the settings (elsewhere nothing changes)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (macOS, musl without mallopt, Windows)
        return False
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
