"""Timing helpers shared by the benchmark modules."""

from __future__ import annotations

import time

import numpy as np


def percentiles(fn, *, repeat: int, warmup: int = 3, number: int = 1) -> dict:
    """Call ``fn`` ``repeat`` times (after ``warmup`` calls); return p50/p99/mean in seconds.

    ``number`` calls are timed together and divided, for calls too short for one clock tick.
    """
    for _ in range(warmup):
        fn()
    samples = np.empty(repeat)
    for i in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        samples[i] = (time.perf_counter() - t0) / number
    return {"p50": float(np.median(samples)), "p99": float(np.percentile(samples, 99)), "mean": float(samples.mean())}
