"""Timing helpers shared by the benchmark scripts (run them as ``python bench/NAME.py``)."""

from __future__ import annotations

import time

import numpy as np


def per_call_us(fn, args_list) -> np.ndarray:
    """Time one call per argument tuple (µs each), after a warm-up pass over the first 200."""
    for args in args_list[:200]:
        fn(*args)
    out = np.empty(len(args_list))
    clock = time.perf_counter_ns
    for i, args in enumerate(args_list):
        t0 = clock()
        fn(*args)
        out[i] = clock() - t0
    return out / 1e3


def best_of(n: int, fn) -> float:
    """The shortest of ``n`` timed calls after one warm-up call, s."""
    fn()
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)
