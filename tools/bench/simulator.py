"""Simulator speed: render N stereo frames at 640x480 and record them to MCAP, per world.

    python -m tools.bench.simulator [--frames 500] [--worlds urban indoor]

Prints a Markdown table: frames/s overall and the time share of rendering (ray casting both
views + sensor effects) and of recording (PNG encoding + MCAP writing). The first call's JIT
compile (cached on disk afterwards) is reported apart.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numba

from onboard.config import load_config
from onboard.io.mcap_log import McapLogWriter
from tools.sim.simulator import StereoSimulator

REPO = Path(__file__).resolve().parents[2]


def bench_world(world: str, frames: int, out_dir: Path) -> dict:
    cfg = load_config(REPO / "configs" / f"sim_{world}.yaml", [f"sim.trajectory.num_frames={frames}"])
    t0 = time.perf_counter()
    sim = StereoSimulator(cfg)
    t_build = time.perf_counter() - t0
    t0 = time.perf_counter()
    sim.frame(0)
    t_first = time.perf_counter() - t0
    render = record = 0.0
    t_all = time.perf_counter()
    with McapLogWriter(out_dir / f"{world}.mcap") as log:
        for i in range(len(sim)):
            t0 = time.perf_counter()
            f = sim.frame(i)
            t1 = time.perf_counter()
            log.write(f)
            t2 = time.perf_counter()
            render += t1 - t0
            record += t2 - t1
    total = time.perf_counter() - t_all
    size_mb = (out_dir / f"{world}.mcap").stat().st_size / 1e6
    return {"world": world, "frames": len(sim), "size": f"{cfg.rig.width}x{cfg.rig.height}x{cfg.rig.channels}",
            "build_s": t_build, "first_s": t_first, "total_s": total, "fps": len(sim) / total,
            "render_ms": 1e3 * render / len(sim), "record_ms": 1e3 * record / len(sim), "mb": size_mb}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=500)
    p.add_argument("--worlds", nargs="+", default=["urban", "indoor"], choices=["urban", "indoor"])
    a = p.parse_args()
    print(f"numba threads: {numba.get_num_threads()}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for w in a.worlds:
            rows.append(bench_world(w, a.frames, Path(tmp)))
    print("\n| world | frames | image | world build | first frame (JIT) | total | frames/s | render / frame "
          "| record / frame | log size |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['world']} | {r['frames']} | {r['size']} | {r['build_s']:.1f} s | {r['first_s']:.1f} s | "
              f"{r['total_s']:.1f} s | {r['fps']:.1f} | {r['render_ms']:.0f} ms | {r['record_ms']:.0f} ms | "
              f"{r['mb']:.0f} MB |")


if __name__ == "__main__":
    main()
