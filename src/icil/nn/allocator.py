"""Keep freed memory in the process (glibc malloc), so that training steps stop page-faulting.

A training step allocates and frees the same few hundred tensors every iteration, many of them
above glibc's (adaptive) mmap threshold or at the top of its heap, which glibc hands back to the
kernel on free; the next iteration then takes a page fault per 4 KiB it touches again (ICIL's
steps did, every iteration). Fixing the mmap threshold at 32 MiB and the trim threshold at 256 MiB keeps
that memory mapped: the allocator then reuses it. Results do not change (only where tensors live);
elsewhere than glibc this does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_BYTES = 32 << 20
TRIM_THRESHOLD_BYTES = 256 << 20

_done = False


def keep_freed_memory() -> None:
    """Set glibc's mmap and trim thresholds for this process (once; a no-op without glibc)."""
    global _done
    if _done:
        return
    _done = True
    name = ctypes.util.find_library("c")
    if name is None:
        return
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)
    mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)
