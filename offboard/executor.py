"""Runs independent per-submap tasks: in the calling process, on a local process pool, or on a Ray cluster
(``offboard.executor``). A task is a module-level function of one JSON-like spec (paths and numbers: the flight
folder and the output folder are the shared storage) returning a JSON-like dict; nothing read from outside the
process is ever pickled (the executors serialise only these specs and results).
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
from typing import Callable

from onboard.config import OffboardConfig

Task = Callable[[dict], dict]
Progress = Callable[[str], None]


def local_workers(cfg: OffboardConfig) -> int:
    """Processes of the local pool: ``cfg.workers``, or the CPU cores over the threads of one task."""
    return cfg.workers or max(1, (os.cpu_count() or 1) // cfg.threads_per_task)


def _report(progress: Progress, done: int, total: int, result: dict) -> None:
    progress(f"{done}/{total} tasks done ({result.get('name', '')}: {result.get('status', '?')})")


def run_local(task: Task, specs: list[dict], cfg: OffboardConfig, progress: Progress) -> list[dict]:
    """Every spec through ``task`` on ``local_workers`` processes (spawned: no forked torch or numba state; one
    worker or one task: in this process). Results in the order of ``specs``."""
    workers = min(local_workers(cfg), len(specs))
    if workers <= 1:
        results = []
        for n, spec in enumerate(specs):
            results.append(task(spec))
            _report(progress, n + 1, len(specs), results[-1])
        return results
    results: list = [None] * len(specs)
    with cf.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(task, spec): i for i, spec in enumerate(specs)}
        for n, future in enumerate(cf.as_completed(futures)):
            results[futures[future]] = future.result()
            _report(progress, n + 1, len(specs), results[futures[future]])
    return results


def run_ray(task: Task, specs: list[dict], cfg: OffboardConfig, progress: Progress) -> list[dict]:
    """Every spec through ``task`` as Ray tasks of ``threads_per_task`` CPUs each, at most ``workers`` at a time (0:
    as many as the cluster schedules), on the cluster at ``ray_address`` (None: a local one, started and stopped
    here). Results in the order of ``specs``."""
    import ray  # only this executor needs it

    started = not ray.is_initialized()
    if started:
        kwargs = {"address": cfg.ray_address} if cfg.ray_address else \
            {"num_cpus": cfg.workers * cfg.threads_per_task if cfg.workers else None, "include_dashboard": False}
        ray.init(logging_level="WARNING", log_to_driver=False, **kwargs)
    try:
        remote = ray.remote(num_cpus=cfg.threads_per_task, max_retries=0)(task)
        limit = cfg.workers or len(specs)
        pending: dict = {}
        results: list = [None] * len(specs)
        queue = list(enumerate(specs))
        done = 0
        while queue or pending:
            while queue and len(pending) < limit:
                i, spec = queue.pop(0)
                pending[remote.remote(spec)] = i
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                i = pending.pop(ref)
                results[i] = ray.get(ref)
                done += 1
                _report(progress, done, len(specs), results[i])
        return results
    finally:
        if started:
            ray.shutdown()


def run_tasks(task: Task, specs: list[dict], cfg: OffboardConfig, progress: Progress = lambda _m: None) -> list[dict]:
    """``task`` over ``specs`` with the configured executor (``local`` or ``ray``)."""
    if not specs:
        return []
    return (run_ray if cfg.executor == "ray" else run_local)(task, specs, cfg, progress)
