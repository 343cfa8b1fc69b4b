"""Poses under load: the onboard process fed in real time while other CPU-bound programs run.

Each run is the main job's flight path (``tools/main_job.py``: ``lsg onboard`` as its own OS
process, the flight replayed over Zenoh in real time, ODOMETRY received over UDP by a stand-in
autopilot) with 0, 1 or 2 busy loops running, each a separate program started in its own session
(``setsid``), as other programs on a companion computer would compete for its cores. Flights: the
main job's drone flight (``configs/sim_indoor.yaml``, 400 frames at 20 Hz) and the simulated urban
drive (``configs/sim_urban.yaml``, 300 frames at 10 Hz), rendered once into ``runs/bench_load/``.

Printed per row, the worst of its runs: poses received (share of frames published), the longest
gap between two poses at the receiver and the count of gaps over 300 ms (ArduPilot marks external
navigation unhealthy after 300 ms), ATE RMSE (SE(3)-aligned) or the KITTI drift, re-initialisations,
pose age when sent (image -> ODOMETRY out) p50 / p99 / max, poses withheld as stale, the frame-rate
tracker's cost per frame (p50), the keyframe rate and the share of mapping keyframes the mapping process kept up
with (``gs.enabled=false``: the map off).

    python -m tools.bench.load [--runs 3] [--rows indoor-0,indoor-1,indoor-2,urban-0,urban-1] [key.sub=value ...]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from onboard.config import load_config
from tools.main_job import SilentProgress, fly_flight, render_or_reuse

REPO = Path(__file__).resolve().parents[2]
FLIGHTS = {"indoor": "sim_indoor.yaml", "urban": "sim_urban.yaml"}
ROWS = ("indoor-0", "indoor-1", "indoor-2", "urban-0", "urban-1")
BUSY_LOOP = "while True: pass"


def start_competitors(n: int) -> list[subprocess.Popen]:
    """``n`` CPU-bound programs, each in its own session (so the scheduler treats it as another program)."""
    return [subprocess.Popen([sys.executable, "-c", BUSY_LOOP], start_new_session=True,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for _ in range(n)]


def stop_competitors(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        p.kill()
        p.wait()


def one_run(flight: str, competitors: int, overrides: list[str], out: Path) -> dict:
    config = str(REPO / "configs" / FLIGHTS[flight])
    cfg = load_config(config, overrides)
    log = REPO / "runs" / "bench_load" / f"{flight}.mcap"
    log.parent.mkdir(parents=True, exist_ok=True)
    render_or_reuse(cfg, log, SilentProgress)
    procs = start_competitors(competitors)
    try:
        import contextlib
        import io

        with contextlib.redirect_stdout(io.StringIO()):  # the main job's step lines and the onboard output
            return fly_flight(cfg, config, overrides, log, out, SilentProgress)
    finally:
        stop_competitors(procs)


def _row(runs: list[dict], flight: str) -> dict:
    """The worst of ``runs`` in each column."""
    pct = [100 * r["odometry_received"] / r["frames_published"] for r in runs]
    accuracy = ([r["ate_rmse_m"] for r in runs] if flight == "indoor"
                else [r["kitti_translation_pct"] if r["kitti_translation_pct"] is not None else float("nan")
                      for r in runs])
    return {"received_pct": min(pct), "longest_gap_ms": max(r["longest_gap_ms"] for r in runs),
            "gaps_over_300ms": max(r["gaps_over_300ms"] for r in runs), "accuracy": max(accuracy),
            "resets": max(r["resets"] for r in runs),
            "age": (max(r["pose_age_ms"]["p50"] for r in runs), max(r["pose_age_ms"]["p99"] for r in runs),
                    max(r["pose_age_ms"]["max"] for r in runs)),
            "withheld": max(r["withheld_stale"] for r in runs), "tracker_ms": max(r["tracker_ms_p50"] for r in runs),
            "keyframes_per_s": max(r["keyframes_per_s"] for r in runs),
            "mapped_pct": min((_mapped_pct(r) for r in runs), default=None) if runs[0].get("mapping") else None}


def _mapped_pct(s: dict) -> float:
    """Share of the mapping keyframes the mapping process tracked and mapped (not dropped from its backlog)."""
    m = s["mapping"]
    return 100.0 * m["processed"] / m["submitted"] if m["submitted"] else 0.0


def _mapping_line(s: dict) -> str:
    m, mapped = s["mapping"], s["mapping"]["processed"]
    k = (s.get("flight") or {}).get("keyframe_ate_m")
    kept = f"; their ATE odometry -> kept {k['odometry']:.4f} -> {k['kept']:.4f} m" if k else ""
    return (f", mapped {mapped}/{m['submitted']} mapping keyframes ({m.get('seeded_only', 0)} seeded only, "
            f"{m['mapping_iterations'] / max(mapped, 1):.1f} mapping iterations each on average{kept})")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--runs", type=int, default=3, help="runs per row (the worst is shown)")
    p.add_argument("--rows", default=",".join(ROWS), help="which rows: <flight>-<competing programs>")
    p.add_argument("overrides", nargs="*", metavar="key.sub=value", help="config overrides of every run")
    a = p.parse_args(argv)
    rows = []
    for name in a.rows.split(","):
        flight, competitors = name.rsplit("-", 1)
        if flight not in FLIGHTS:
            p.error(f"unknown flight {flight!r} in --rows (one of {', '.join(FLIGHTS)})")
        runs = []
        for i in range(a.runs):
            s = one_run(flight, int(competitors), a.overrides, REPO / "runs" / "bench_load" / f"{name}-{i}")
            runs.append(s)
            acc = (f"ATE {s['ate_rmse_m']:.3f} m" if flight == "indoor" else
                   f"drift {s['kitti_translation_pct']:.2f} %" if s["kitti_translation_pct"] is not None else "drift n/a")
            print(f"{name} run {i + 1}: {s['odometry_received']}/{s['frames_published']} poses, longest gap "
                  f"{s['longest_gap_ms']:.0f} ms, {s['gaps_over_300ms']} gaps > 300 ms, {acc}, resets {s['resets']}, "
                  f"age p99 {s['pose_age_ms']['p99']:.0f} ms, withheld {s['withheld_stale']}, dropped "
                  f"{s['frames_dropped']}, degraded statuses {s['degraded_statuses']}"
                  + (_mapping_line(s) if s.get("mapping") else ", map off"), flush=True)
        rows.append((name, flight, int(competitors), _row(runs, flight)))
        (REPO / "runs" / "bench_load" / f"{name}.json").write_text(json.dumps(runs, indent=2) + "\n")
    print(f"\nworst of {a.runs} runs per row\n")
    print("| flight | other programs | poses received | longest gap | gaps > 300 ms | ATE / drift | resets | "
          "pose age p50 / p99 / max | withheld stale | tracker per frame | keyframes/s | mapping keyframes mapped |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, flight, competitors, r in rows:
        acc = f"{r['accuracy']:.3f} m" if flight == "indoor" else f"{r['accuracy']:.2f} %"
        mapped = "map off" if r["mapped_pct"] is None else f"{r['mapped_pct']:.0f} %"
        print(f"| {flight} | {competitors} | {r['received_pct']:.1f} % | {r['longest_gap_ms']:.0f} ms | "
              f"{r['gaps_over_300ms']} | {acc} | {r['resets']} | {r['age'][0]:.0f} / {r['age'][1]:.0f} / "
              f"{r['age'][2]:.0f} ms | {r['withheld']} | {r['tracker_ms']:.1f} ms | {r['keyframes_per_s']:.1f} | "
              f"{mapped} |")


if __name__ == "__main__":
    main()
