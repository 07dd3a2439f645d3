"""Independent parts of one query's work, run at once on the CPU's cores.

XLA on CPU runs the render's many small gather-heavy fusions on little more than one core, and
OpenCV's RANSAC on one. Where the work splits into parts that do not interact (the rays of a
render, the rows of a matching, two RANSACs on the same matches), the parts run on threads:
JAX and OpenCV release the GIL while they compute, so the parts use the idle cores and each
gives the result it would give alone. One pool per process.
"""

from __future__ import annotations

import functools
import os
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Callable, Sequence


def cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS reports one)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def even_parts(n: int, min_size: int) -> int:
    """How many equal parts to split ``n`` items into: at most one per core (:func:`cores`),
    each of at least ``min_size`` items, and a divisor of ``n`` (equal shapes: one compiled
    program for all the parts)."""
    parts = max(1, min(cores(), n // max(1, min_size)))
    while n % parts:
        parts -= 1
    return parts


@functools.cache
def _pool() -> ThreadPoolExecutor:
    return ThreadPoolExecutor(max(2, cores()), thread_name_prefix="jaxloc")


def submit(fn: Callable, *args) -> Future:
    """``fn(*args)`` on the pool's threads."""
    return _pool().submit(fn, *args)


def run_parts(fn: Callable, parts: Sequence[tuple]) -> list:
    """``[fn(*p) for p in parts]``, the parts at once: the first on the calling thread, the
    others on the pool's. ``fn`` must wait for its own result (e.g. ``jax.block_until_ready``)
    so that the parts overlap in time, and must not itself wait on work it submits to the
    pool (a full pool of such waits would never finish)."""
    futures = [submit(fn, *p) for p in parts[1:]]
    return [fn(*parts[0])] + [f.result() for f in futures]
