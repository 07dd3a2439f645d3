"""Timing helpers shared by the benchmarks: warm-up, block_until_ready, compile time apart."""

from __future__ import annotations

import statistics
import time


def _block(x):
    import jax

    return jax.block_until_ready(x)


def compile_and_time(jitted, *args, repeats: int = 5) -> tuple[float, float]:
    """(compile seconds via ``jitted.lower(*args).compile()``, median run seconds)."""
    t0 = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    _block(compiled(*args))  # warm-up
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        _block(compiled(*args))
        runs.append(time.perf_counter() - t0)
    return compile_s, statistics.median(runs)
