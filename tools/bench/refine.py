"""Offboard structure refinement on the loop-closure benchmark's flights (``tools.bench.loops``: flown once through
``lsg onboard``, urban at 320x240, indoor at 640x480; flown here when missing): held-out PSNR / SSIM before / after,
the paper's ablation, time per submap, and the per-submap tasks on Ray with 1 and 2 workers.

Per flight: loop closure, pose graph and Gaussian adjustment once; then refinement of ``--submaps`` submaps evenly
spread over the flight (all: 0), ``--runs`` times with seeds 0, 1, ... (the random keyframe order per step), scored on
held-out frames (input frames that were not keyframes, from the input log, at the onboard flight log's poses carried
into the optimised frame; masked by the render's silhouette); the merged map at the same views. Then the ablation
(spheres / ellipsoids / ellipsoids + scale regularisation, seed 0), and with ``--ray`` the same submaps as Ray tasks
(1 thread each, ``--ray-iterations`` steps) with 1 and then 2 workers on one local Ray cluster (its start-up timed
apart), with the wall time projected for N workers from the per-task times.

    python -m tools.bench.refine urban|indoor|both [--runs 3] [--submaps 4] [--ray] [key.sub=value ...]
    python -m tools.bench.refine both --runs 0 --ray     # the Ray table only
"""
from __future__ import annotations

import argparse
import heapq
import json
import time
from pathlib import Path
from typing import Optional

import numpy as np

from offboard.map_report import evaluate_refinement
from offboard.outputs import write_outputs
from offboard.refine.flight import merged_map, refine_submaps
from offboard.run import close_loops, flight_config
from onboard.config import RigConfig
from tools.bench.loops import fly

REPO = Path(__file__).resolve().parents[2]
OUT = REPO / "runs" / "bench_refine"
ABLATION = {"spheres": ["refine.anisotropic=false", "refine.scale_weight=0"], "ellipsoids": ["refine.scale_weight=0"]}
DEFAULT_ROW = "ellipsoids + scale regularisation"  # the default refinement: run 1 (seed 0)


def spread(submaps: list, n: int) -> list:
    """``n`` submaps evenly spread over the flight (all when n is 0 or more than there are)."""
    if not n or n >= len(submaps):
        return submaps
    return [submaps[i] for i in np.linspace(0, len(submaps) - 1, n).round().astype(int)]


def projected_wall_s(task_s: list[float], workers: int, overhead_s: float) -> float:
    """Wall time of ``task_s`` on ``workers`` (longest task first to the least loaded worker) plus a fixed start-up."""
    loads = [0.0] * workers
    for t in sorted(task_s, reverse=True):
        heapq.heapreplace(loads, loads[0] + t)
    return max(loads) + overhead_s


def _fmt(s: dict) -> str:
    return "n/a" if s["psnr"] is None else f"{s['psnr']:.2f} dB / {s['ssim']:.3f} ({100 * s['coverage']:.0f} %)"


def refine_and_score(name: str, flight_dir: Path, result, chosen, overrides: list[str], out: Path, log: Path,
                     renders: Optional[Path] = None):
    """Refine ``chosen`` (their adjusted PLYs in ``out/submaps``) into ``out/refined`` and score them."""
    cfg = flight_config(result.flight, overrides)
    intrinsics = RigConfig(**result.flight["rig"]).calibration.intrinsics
    t = time.perf_counter()
    results = refine_submaps(flight_dir, chosen, out, intrinsics, cfg, lambda m: print(f"  {name}: {m}", flush=True))
    wall = time.perf_counter() - t
    merged = merged_map(results, result.submaps)
    ev = evaluate_refinement(chosen, results, merged, log, log.with_name("onboard.mcap"), intrinsics, cfg, renders)
    return results, ev, wall


def ray_row(name: str, flight_dir: Path, result, chosen, out: Path, overrides: list[str], iterations: int) -> str:
    """The Ray table's row: ``chosen`` refined as Ray tasks (one thread each) with 1 and then 2 workers on one local
    cluster started for both (its start-up timed apart: a deployment keeps its cluster running)."""
    import ray

    t = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING", log_to_driver=False)
    start_s = time.perf_counter() - t
    walls, tasks = {}, []
    try:
        for workers in (1, 2):
            extra = [*overrides, "offboard.executor=ray", f"offboard.workers={workers}", "offboard.threads_per_task=1",
                     f"refine.iterations={iterations}"]
            cfg = flight_config(result.flight, extra)
            t = time.perf_counter()
            results = refine_submaps(flight_dir, chosen, out, result.keyframes.intrinsics, cfg)
            walls[workers] = time.perf_counter() - t
            tasks = [r["seconds"] for r in results if r["status"] == "refined"]
    finally:
        ray.shutdown()
    overhead = max(0.0, walls[1] - sum(tasks))
    projection = ", ".join(f"{n}: {projected_wall_s(tasks, n, overhead):.0f} s" for n in (4, 8, 16))
    return (f"| {name} | {len(chosen)} x {iterations} | {start_s:.0f} s | {walls[1]:.0f} s | {walls[2]:.0f} s | "
            f"{walls[1] / walls[2]:.2f}x | {projection} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("flight", choices=("urban", "indoor", "both"))
    ap.add_argument("--runs", type=int, default=3, help="scored runs (seeds 0, 1, ...) and the ablation (0: neither)")
    ap.add_argument("--submaps", type=int, default=4, help="submaps refined per flight, evenly spread (0: all)")
    ap.add_argument("--ray", action="store_true", help="also time the tasks on Ray with 1 and 2 workers")
    ap.add_argument("--ray-iterations", type=int, default=1000)
    ap.add_argument("overrides", nargs="*", metavar="key.sub=value", help="on the offboard config")
    a = ap.parse_intermixed_args()
    names = ("urban", "indoor") if a.flight == "both" else (a.flight,)
    rows, ablation_rows, time_rows, ray_rows = [], [], [], []
    for name in names:
        flight_dir, log = fly(name, refly=False)
        result = close_loops(flight_dir, a.overrides, progress=lambda m: print(f"  {name}: {m}", flush=True))
        out = OUT / name
        write_outputs(result, out)
        chosen = spread(result.submaps, a.submaps)
        ids = " ".join(str(m.submap_id) for m in chosen)
        print(f"{name}: refining submaps {ids} of {len(result.submaps)}", flush=True)
        for run in range(a.runs):
            results, ev, wall = refine_and_score(name, flight_dir, result, chosen, [*a.overrides, f"gs.seed={run}"],
                                                 out, log, out / "renders.png" if run == 0 else None)
            rows.append(f"| {name} | {run + 1} | {ids} | {ev['held_out_views']} | {_fmt(ev['before'])} | "
                        f"{_fmt(ev['after'])} | {ev['after']['psnr'] - ev['before']['psnr']:+.2f} dB | "
                        f"{_fmt(ev['after_on_before_pixels'])} | "
                        f"{ev['after_on_before_pixels']['psnr'] - ev['before']['psnr']:+.2f} dB | {_fmt(ev['merged'])} |")
            done = [r for r in results if r["status"] == "refined"]
            per_1000 = [1000 * r["seconds"] / r["iterations"] for r in done]
            time_rows.append(f"| {name} | {run + 1} | {np.mean([r['gaussians_before'] for r in done]):.0f} | "
                             f"{np.mean(per_1000):.1f} s (min {min(per_1000):.1f}, max {max(per_1000):.1f}) | "
                             f"{wall:.0f} s |")
            (out / f"run{run + 1}.json").write_text(json.dumps({"results": results, "evaluation": ev}, indent=1))
            if run == 0:
                default = f"| {name} | {DEFAULT_ROW} | {_fmt(ev['before'])} | {_fmt(ev['after'])} |"
        if a.runs:  # the ablation's last row is run 1
            for label, extra in ABLATION.items():
                _, ev, _ = refine_and_score(name, flight_dir, result, chosen, [*a.overrides, *extra, "gs.seed=0"], out,
                                            log)
                ablation_rows.append(f"| {name} | {label} | {_fmt(ev['before'])} | {_fmt(ev['after'])} |")
            ablation_rows.append(default)
        if a.ray:
            ray_rows.append(ray_row(name, flight_dir, result, chosen, out, a.overrides, a.ray_iterations))
    if rows:
        print("\nheld-out PSNR / SSIM (coverage), before / after refinement (each on its render's silhouette; and after "
              "on the pixels the map covered before):\n\n| flight | run | submaps | views | before | after | gain | "
              "after, same pixels | gain, same pixels | merged map |\n|---|---|---|---|---|---|---|---|---|---|")
        print("\n".join(rows))
        print("\nablation (seed 0):\n\n| flight | refinement | before | after |\n|---|---|---|---|")
        print("\n".join(ablation_rows))
        print("\ntime per submap per 1000 iterations (the offboard defaults: a local pool, one thread per task):\n\n"
              "| flight | run | Gaussians per submap | per 1000 iterations | wall |\n|---|---|---|---|---|")
        print("\n".join(time_rows))
    if ray_rows:
        print("\nRay (one local cluster for both runs, 1 thread per task):\n\n| flight | tasks | cluster start | 1 worker "
              "| 2 workers | speed-up | projected for N workers |\n|---|---|---|---|---|---|---|")
        print("\n".join(ray_rows))


if __name__ == "__main__":
    main()
