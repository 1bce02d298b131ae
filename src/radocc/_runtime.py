"""Process-level settings for training and evaluation on CPU."""
from __future__ import annotations

import ctypes
import sys

_DONE = False


def keep_freed_memory() -> bool:
    """Ask glibc malloc to keep freed memory for reuse instead of returning it to the kernel.

    By default glibc serves every allocation above 32 MB with a fresh ``mmap`` and unmaps it on free,
    so each training step faults in (and zeroes) gigabytes of new pages: on the project's 2-core
    machine the kernel time of that was ~50-100% of a distillation step (0.44 s of system time per
    GB allocated, measured). Raising the mmap and trim thresholds makes the heap reuse those pages.
    The process keeps its peak heap. No-op (False) off glibc Linux.
    """
    global _DONE
    if _DONE:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3
        ok = libc.mallopt(M_MMAP_THRESHOLD, 2**31 - 1) == 1
        ok &= libc.mallopt(M_TRIM_THRESHOLD, 2**31 - 1) == 1
        ok &= libc.mallopt(M_TOP_PAD, 256 << 20) == 1
    except (OSError, AttributeError):
        return False
    _DONE = bool(ok)
    return _DONE
