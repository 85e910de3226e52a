"""The benchmarks' one timer and memory probe."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path


def _rss_kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return -1


def peak_extra_memory(fn: Callable[[], object]) -> tuple[object, float]:
    """Run ``fn`` and return (result, peak extra resident memory in MiB) on Linux: resets the
    process's peak RSS (``/proc/self/clear_refs``), then reads ``VmHWM - VmRSS(before)``."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        before = _rss_kib("VmRSS")
        out = fn()
        peak = _rss_kib("VmHWM")
        return out, max(0.0, (peak - before) / 1024)
    except OSError:
        return fn(), float("nan")


def timeit(fn: Callable[[], object], repeat: int = 3, min_time: float = 0.0) -> float:
    """Best-of-``repeat`` wall time in seconds (one warm-up call first)."""
    fn()
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best
