"""Freed memory kept in the process for the next frame (glibc's malloc thresholds).

A scan allocates and frees frame-sized arrays many times (each transform's output, each
plane, each solver's work arrays: 0.5-50 MB). glibc serves an allocation above its mmap
threshold (128 KiB at first, raised as such blocks are freed) with a fresh mapping, and
hands the top of its heap back to the kernel once more than its trim threshold is free. Either
way the next array's pages are new, and the first touch of each costs a page fault, which on
a virtual machine costs several times a native one. Fixed thresholds keep what a scan frees for the next
one; the process's memory then stays at its peak instead of returning to the kernel between
frames (that peak is bounded: one frame's arrays per scan thread).

An operator's own ``MALLOC_MMAP_THRESHOLD_`` or ``MALLOC_TRIM_THRESHOLD_`` is left alone, and
outside glibc (other C libraries, other systems) nothing is changed.
"""

from __future__ import annotations

import ctypes
import functools
import os
import sys

#: glibc's mallopt parameters (malloc.h)
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
#: Blocks up to this size come from the heap, whose freed space is reused (32 MiB: glibc's
#: largest mmap threshold on 64-bit systems; a full-sensor float64 frame is still mapped).
MMAP_THRESHOLD = 32 * 1024 * 1024
#: Free space at the heap's top kept, not returned to the kernel.
TRIM_THRESHOLD = 1024 * 1024 * 1024


@functools.cache
def retain_freed_memory() -> bool:
    """Set the thresholds once for this process; True when they were set."""
    if not sys.platform.startswith("linux"):
        return False
    if "MALLOC_MMAP_THRESHOLD_" in os.environ or "MALLOC_TRIM_THRESHOLD_" in os.environ:
        return False  # the operator's choice
    try:
        libc = ctypes.CDLL(None)
        if not hasattr(libc, "gnu_get_libc_version"):
            return False  # not glibc: its mallopt takes other parameters, or none
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD))
