"""Process-level malloc setting that makes CPU inference much faster on Linux.

A forward pass at 1152 x 832 allocates and frees several GB of large temporaries. glibc serves
blocks above its mmap threshold (at most 32 MB by default) with fresh ``mmap`` pages and unmaps
them on ``free``, so every such tensor page-faults its pages in again (about 3.4 million faults,
roughly a third of the time of a cold forward pass on a 2-core machine). Raising the mmap and
trim thresholds lets freed blocks be reused instead, at the price of a resident set that stays
near its peak (about +100 MB at the DTU preset). The mmap threshold stays at 96 MB: the few
larger temporaries of a forward pass (about ten, of 100-140 MB) keep their own mappings, since
a block of that size back in the heap is soon split by smaller ones and the heap grows by the
next large one (about 100 MB more peak memory at 1152 x 832, for no measurable time).

Call :func:`reuse_freed_memory` once, early, in a process that runs the model on the CPU (the
command-line tools do). It changes nothing else and is a no-op where glibc is not the C library.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3


def reuse_freed_memory(mmap_threshold: int = 96 << 20, trim_threshold: int = 1 << 30) -> bool:
    """Keep freed heap blocks for reuse: ``mallopt`` M_MMAP_THRESHOLD and M_TRIM_THRESHOLD.

    Args:
        mmap_threshold: allocations above this many bytes still get their own mapping.
        trim_threshold: free memory at the top of the heap above this is returned to the OS.

    Returns:
        True if glibc accepted both settings, False otherwise (other platforms, other libc).
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold))) and bool(mallopt(_M_TRIM_THRESHOLD, int(trim_threshold)))
