"""Keep freed memory in the process (glibc malloc), so that training steps stop page-faulting; and
start worker processes with malloc on transparent huge pages.

A training step allocates and frees the same few hundred tensors every iteration, many of them
above glibc's (adaptive) mmap threshold or at the top of its heap, which glibc hands back to the
kernel on free; the next iteration then takes a page fault per 4 KiB it touches again (ICIL's
steps did, every iteration). Fixing the mmap threshold at 32 MiB and the trim threshold at 256 MiB keeps
that memory mapped: the allocator then reuses it. Results do not change (only where tensors live);
elsewhere than glibc this does nothing.

A training step of ICIL's 25 members per process streams some 40 MB (its Adam alone 42 MB), 4 KiB
pages of dozens of tensors per member: far more pages than the TLB maps, and each miss a page walk
(a two-level one in a virtual machine). :func:`huge_pages_for_workers` has the worker processes
started inside it run glibc's malloc on transparent huge pages (2 MiB), through the glibc tunable
``glibc.malloc.hugetlb=1``, which glibc reads only at a process's start: ICIL's whole-machine benchmark
ran 4-8% faster with it. Unknown to glibc before 2.35 (and to other C libraries), it then does nothing.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
from collections.abc import Iterator

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_BYTES = 32 << 20
TRIM_THRESHOLD_BYTES = 256 << 20

HUGE_PAGES_TUNABLE = "glibc.malloc.hugetlb=1"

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


@contextlib.contextmanager
def huge_pages_for_workers() -> Iterator[None]:
    """Processes started inside run glibc's malloc on transparent huge pages (``GLIBC_TUNABLES``
    gains :data:`HUGE_PAGES_TUNABLE`); this process's environment is restored on exit."""
    before = os.environ.get("GLIBC_TUNABLES")
    os.environ["GLIBC_TUNABLES"] = HUGE_PAGES_TUNABLE if not before else f"{before}:{HUGE_PAGES_TUNABLE}"
    try:
        yield
    finally:
        if before is None:
            del os.environ["GLIBC_TUNABLES"]
        else:
            os.environ["GLIBC_TUNABLES"] = before
