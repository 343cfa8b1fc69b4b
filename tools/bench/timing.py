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


def print_stage_table(rows: list[tuple[str, tuple[float, float]]], title: str, digits: int = 1) -> None:
    """rows of (stage, (median ms, p90 ms)) as a Markdown table."""
    print(f"| {title} | median ms | p90 ms |")
    print("|---|---|---|")
    for name, (med, p90) in rows:
        print(f"| {name} | {med:.{digits}f} | {p90:.{digits}f} |")
