"""The benchmarks' one timer and memory probe: every bench in :mod:`trnet.bench` times with these.

* :class:`Stopwatch`: one timed block (a first call, an export, a pass over a cache, a step);
* :func:`best_of`: best-of-``repeat`` wall time of several functions that take turns, so that
  load from other processes hits them alike (a bench and its baseline, measured in one run);
* :func:`timeit`: :func:`best_of` for one function;
* :func:`percentiles`: wall-clock p50/p99 and the median thread CPU time of many calls;
* :func:`ratio`: a time over its baseline's;
* :func:`peak_extra_memory`: the peak resident memory a call adds.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path

import torch


class Stopwatch:
    """Wall time of a block: ``with Stopwatch() as w: ...`` then ``w.seconds``; inside the block
    (or after ``w = Stopwatch().start()``) ``w.elapsed()`` reads the time so far."""

    def __init__(self) -> None:
        self.seconds = math.nan
        self._t0 = math.nan

    def start(self) -> Stopwatch:
        self._t0 = time.perf_counter()
        return self

    def __enter__(self) -> Stopwatch:
        return self.start()

    def elapsed(self) -> float:
        return time.perf_counter() - self._t0

    def __exit__(self, *exc: object) -> None:
        self.seconds = self.elapsed()


def best_of(fns: dict[str, Callable[[], object]], repeat: int = 3,
            warmup: int = 1) -> dict[str, float]:
    """Best-of-``repeat`` wall time (seconds) of each function, the functions taking turns
    after ``warmup`` calls each."""
    if repeat < 1:
        raise ValueError(f"best_of(repeat): expected >= 1, got {repeat}")
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    best = {name: math.inf for name in fns}
    for _ in range(repeat):
        for name, fn in fns.items():
            with Stopwatch() as w:
                fn()
            best[name] = min(best[name], w.seconds)
    return best


def timeit(fn: Callable[[], object], repeat: int = 3, warmup: int = 1) -> float:
    """Best-of-``repeat`` wall time of ``fn`` in seconds (``warmup`` calls first)."""
    return best_of({"fn": fn}, repeat, warmup)["fn"]


def percentiles(fn: Callable[[], object], repeat: int, warmup: int = 2) -> dict:
    """Wall-clock p50/p99 (ms) over ``repeat`` calls, and the median thread CPU time (ms): on
    a loaded machine wall time also counts the time the thread waited for a core."""
    if repeat < 1:
        raise ValueError(f"percentiles(repeat): expected >= 1, got {repeat}")
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(repeat):
        c0 = time.thread_time()
        with Stopwatch() as w:
            fn()
        cpu.append(time.thread_time() - c0)
        wall.append(w.seconds)
    wall_t, cpu_t = torch.tensor(wall) * 1e3, torch.tensor(cpu) * 1e3
    return {"p50_ms": float(wall_t.quantile(0.5)), "p99_ms": float(wall_t.quantile(0.99)),
            "cpu_p50_ms": float(cpu_t.quantile(0.5)), "repeat": repeat}


def ratio(seconds: float, baseline_seconds: float) -> float:
    """``seconds / baseline_seconds``: above 1, slower than the baseline measured in the same
    run; ``nan`` when the baseline took no measurable time."""
    return seconds / baseline_seconds if baseline_seconds > 0 else math.nan


def _rss_kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return -1


def peak_extra_memory(fn: Callable[[], object]) -> tuple[object, float]:
    """Run ``fn`` and return (result, peak extra resident memory in MiB) on Linux: resets the
    process's peak RSS (``/proc/self/clear_refs``), then reads ``VmHWM - VmRSS(before)``;
    ``nan`` where ``/proc`` is not there."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        before = _rss_kib("VmRSS")
    except OSError:
        return fn(), math.nan
    out = fn()
    peak = _rss_kib("VmHWM")
    return out, max(0.0, (peak - before) / 1024)


def synchronize(device: torch.device) -> None:
    """Wait for ``device``'s queued work (a no-op off CUDA), so that a timer measures it."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
