"""Warp's CPU backend runs a launch on one thread: these helpers cut a launch into contiguous index ranges and run
the pieces concurrently from a thread pool (a CPU launch is a ctypes call, which releases the GIL).

Only kernels whose threads write disjoint outputs may be split; the pieces then compute exactly what the whole
launch does, whatever the number of threads. Warp's ``atomic_add`` is a plain read-modify-write on the CPU, so a
kernel that accumulates into shared entries must stay one launch (or accumulate into a row per piece).
"""

from __future__ import annotations

import os
import weakref
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from abf_ros.errors import ConfigError


def usable_cpus() -> int:
    """CPUs this process may run on (its affinity mask, not the machine's count)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def resolve_threads(threads: int | None, work: int, min_per_thread: int) -> int:
    """``threads`` checked, or by default the usable CPUs, but no more than one per ``min_per_thread`` items."""
    if threads is None:
        return max(1, min(usable_cpus(), work // max(min_per_thread, 1)))
    if not isinstance(threads, (int, np.integer)) or isinstance(threads, bool) or threads < 1:
        raise ConfigError("threads", threads, "an integer >= 1")
    return int(threads)


def split_range(n: int, parts: int) -> list[tuple[int, int]]:
    """``parts`` contiguous (start, end) ranges covering [0, n), sizes differing by at most one."""
    bounds = np.linspace(0, n, parts + 1).astype(int)
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


class LaunchPool:
    """Runs a group of callables (recorded launches, one per index range) concurrently on the calling thread and
    ``threads - 1`` workers, and waits for all. Each thread takes the next callable when it has run its last, so
    with more ranges than threads a thread slowed by another process, or ranges of unequal work, leave the rest to
    the others. With one thread it is a plain loop."""

    def __init__(self, threads: int) -> None:
        self.threads = int(threads)
        self._pool = ThreadPoolExecutor(self.threads - 1) if self.threads > 1 else None
        if self._pool is not None:
            weakref.finalize(self, self._pool.shutdown, wait=False)

    def run(self, group: Sequence[Callable[[], None]]) -> None:
        if self._pool is None or len(group) == 1:
            for call in group:
                call()
            return
        todo = iter(group)  # shared: under the GIL each next() hands a callable to exactly one thread

        def drain() -> None:
            for call in todo:
                call()

        futures = [self._pool.submit(drain) for _ in range(min(self.threads, len(group)) - 1)]
        drain()
        for f in futures:
            f.result()
