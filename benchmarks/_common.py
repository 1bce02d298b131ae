"""Shared helpers for the benchmarks: peak-RSS monitor and timing."""
from __future__ import annotations

import ctypes
import json
import os
import threading
import time
from pathlib import Path

_PAGE = os.sysconf("SC_PAGE_SIZE")


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * _PAGE


def release_memory() -> None:
    """Give freed heap back to the OS so the next measurement starts from a low baseline."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except OSError:
        pass


class PeakMemory:
    """Peak resident memory above the starting level while the block runs (polled every 2 ms)."""

    def __enter__(self) -> "PeakMemory":
        release_memory()
        self.base = rss_bytes()
        self.peak = self.base
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._poll, daemon=True)
        self._thread.start()
        return self

    def _poll(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, rss_bytes())
            time.sleep(0.002)

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, rss_bytes())

    @property
    def peak_bytes(self) -> int:
        return self.peak - self.base


def report(doc: dict, json_path: str | None) -> None:
    """Print the benchmark's JSON line and, when asked, write it to a file."""
    print("\nJSON " + json.dumps(doc))
    if json_path:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(doc, indent=2))
