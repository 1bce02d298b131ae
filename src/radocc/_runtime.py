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


_NOISE = (
    # radocc writes partial.json into a run folder before training, so Lightning always finds it non-empty
    r"Checkpoint directory .* exists and is not empty",
    # Lightning 2.6's own use of torch's pytree API, not radocc's
    r"`isinstance\(treespec, LeafSpec\)` is deprecated",
)


class _DropTip:
    """A logging filter that drops Lightning's advertisement for its cloud logger."""

    def filter(self, record) -> bool:
        return not str(record.getMessage()).startswith("💡 Tip")


_DROP_TIP = _DropTip()


def quiet_lightning() -> None:
    """Keep the command line's output to what the user asked for: the warnings Lightning prints on every
    radocc run that say nothing about it (above), and its cloud-logger tip. Called by the CLI only;
    library users keep every warning."""
    import logging
    import warnings

    for message in _NOISE:
        warnings.filterwarnings("ignore", message=message)
    for name in ("lightning.pytorch.utilities.rank_zero", "pytorch_lightning.utilities.rank_zero"):
        logging.getLogger(name).addFilter(_DROP_TIP)  # one instance: a second call adds nothing
