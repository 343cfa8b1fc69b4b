"""Timing helper shared by the benchmarks."""
from __future__ import annotations

import time
from typing import Callable

import numpy as np


def median_p90_ms(fn: Callable[[], object], repeats: int = 30) -> tuple[float, float]:
    """Run ``fn`` once to warm up, then ``repeats`` times: (median, 90th percentile) in ms."""
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(1e3 * (time.perf_counter() - t0))
    return float(np.median(ts)), float(np.percentile(ts, 90))
