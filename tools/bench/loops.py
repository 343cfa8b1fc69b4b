"""Offboard loop closure on simulated flights with revisits (what ``lsg offboard run`` does, measured against the
ground truth afterwards; nothing inside the pipeline reads it).

Each flight is rendered (or reused), flown once through the main job's flight path (``lsg onboard`` as its own OS
process with its mapping process, fed in real time over Zenoh; the flight folder it writes is what a drone uploads)
and then closed ``--runs`` times:

- ``urban``: the urban drive along the whole KITTI 00 path (4541 frames at 10 Hz, 320x240, 3.6 km; the real
  trajectory revisits its streets many times);
- ``indoor``: the indoor flight around the simulator's procedural loop (an 8 m rounded square at 1 m/s, 1.5 m up,
  twice round: 1200 frames at 20 Hz, 640x480, the rig's own resolution: at 320x240 the stereo depth's noise leaves
  the odometry ~2 % short, a scale error loops cannot observe).

Prints per flight and run: loops accepted, false loops (off by > 1 m or 5 deg from the ground truth's relative pose),
recall (revisits within 5 m and 30 deg with an accepted loop), ATE RMSE of the keyframes before / after; the
relative-pose error of the accepted loops, PnP prior vs render-refined; time per stage; then one injected false loop
(a keyframe said to be at the place of one 50 m or more away) and how much it changes the ATE after optimisation.

    python -m tools.bench.loops urban|indoor|both [--runs N] [--refly] [key.sub=value ...]
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from offboard.loop_evaluation import evaluate_loops, ground_truth_in_estimate_frame
from offboard.outputs import write_outputs
from offboard.run import close_loops
from onboard.config import load_config
from onboard.geometry.se3 import interpolate_poses
from onboard.io.mcap_log import read_ground_truth
from onboard.submap.format import read_flight
from tools.bench.store import SMALL
from tools.main_job import SilentProgress, fly_flight, render_or_reuse

REPO = Path(__file__).resolve().parents[2]
OUT = REPO / "runs" / "bench_loops"
# urban at 320x240 (the store benchmark's flight: 4541 frames), indoor at the rig's 640x480; keyframes the mapping
# process has no time for are catalogued (in the keyframe database at their odometry pose, without Gaussians)
FLIGHTS = {
    "urban": ("sim_urban.yaml", [*SMALL["urban"], "sim.trajectory.num_frames=4541"]),
    "indoor": ("sim_indoor.yaml", ["sim.trajectory.kind=loop", "sim.trajectory.size_m=8.0",
                                   "sim.trajectory.speed_mps=1.0", "sim.trajectory.altitude_m=1.5",
                                   "sim.trajectory.num_frames=1200"]),
}
FALSE_LOOP_MIN_M = 50.0


def fly(name: str, refly: bool) -> tuple[Path, Path]:
    """The flight folder and the flight log of ``name`` (flown only when missing, incomplete or ``refly``)."""
    config, overrides = FLIGHTS[name]
    config = str(REPO / "configs" / config)
    cfg = load_config(config, overrides)
    out = OUT / name
    out.mkdir(parents=True, exist_ok=True)
    log = out / "flight.mcap"
    print(f"{name}: rendering / reusing {cfg.sim.trajectory.num_frames} frames: "
          f"{render_or_reuse(cfg, log, SilentProgress)}", flush=True)
    flight_dir = out / "flight"
    done = (flight_dir / "flight.json").is_file() and read_flight(flight_dir).get("complete")
    if refly or not done:
        print(f"{name}: flying it (real time)", flush=True)
        fly_flight(cfg, config, overrides, log, out, SilentProgress, zenoh_endpoint="tcp/127.0.0.1:7452")
    return flight_dir, log


def _false_loop(result, gt) -> tuple[int, int, np.ndarray]:
    """A keyframe 60 % into the flight said to be exactly at an older keyframe >= 50 m away (ground truth)."""
    st = result.keyframes.stamps_ns
    p = interpolate_poses(*gt, st)[:, :3, 3]
    q = int(0.6 * len(st))
    far = [j for j in range(q) if np.linalg.norm(p[j] - p[q]) >= FALSE_LOOP_MIN_M]
    if not far:
        far = [int(np.argmax(np.linalg.norm(p[:q] - p[q], axis=1)))]
    return q, far[len(far) // 2], np.eye(4)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("flight", choices=("urban", "indoor", "both"))
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--refly", action="store_true", help="fly the flight again even when its folder is there")
    ap.add_argument("overrides", nargs="*", metavar="key.sub=value", help="on the offboard config")
    a = ap.parse_intermixed_args()
    names = ("urban", "indoor") if a.flight == "both" else (a.flight,)
    rows, loop_rows, stage_rows, inject_rows = [], [], [], []
    for name in names:
        flight_dir, log = fly(name, a.refly)
        gt = read_ground_truth(log)
        for run in range(1, a.runs + 1):
            result = close_loops(flight_dir, a.overrides, progress=lambda m: print(f"  {name}: {m}", flush=True))
            ev = evaluate_loops(result, gt)
            if run == 1:
                write_outputs(result, OUT / name / "offboard", ev, ground_truth_in_estimate_frame(result, gt))
            recall = "n/a" if ev["recall"] is None else f"{ev['revisits_with_loop']} / {ev['revisits']}"
            rows.append(f"| {name} | {run} | {len(result.keyframes)} | {len(result.accepted)} | {ev['false_loops']} | "
                        f"{recall} | {ev['ate_before_m']:.3f} m | {ev['ate_after_m']:.3f} m | "
                        f"{ev['ate_after_m'] / ev['ate_before_m']:.2f} |")
            if ev["refined_loops"]:
                loop_rows.append(f"| {name} | {run} | {ev['refined_loops']} | {ev['refined_loops_median_pnp_m']:.3f} m, "
                                 f"{ev['refined_loops_median_pnp_deg']:.3f} deg | "
                                 f"{ev['refined_loops_median_final_m']:.3f} m, "
                                 f"{ev['refined_loops_median_final_deg']:.3f} deg |")
            s = result.seconds
            stage_rows.append(f"| {name} | {run} | " + " | ".join(f"{s.get(k, 0.0):.1f}" for k in STAGES) + " |")
            (OUT / name / f"run{run}.json").write_text(json.dumps({k: v for k, v in ev.items()}, indent=1))
        q, m, T = _false_loop(result, gt)
        injected = close_loops(flight_dir, a.overrides, injected=((q, m, T),))
        ev_inj = evaluate_loops(injected, gt)
        kept = any(lp.accepted and lp.refine_reason == "injected" for lp in injected.loops)
        change = 100 * abs(ev_inj["ate_after_m"] - ev["ate_after_m"]) / ev["ate_after_m"]
        inject_rows.append(f"| {name} | keyframe {injected.keyframes.nodes[q].keyframe_id} at keyframe "
                           f"{injected.keyframes.nodes[m].keyframe_id} | {'kept' if kept else 'rejected'} | "
                           f"{ev['ate_after_m']:.3f} m | {ev_inj['ate_after_m']:.3f} m | {change:.1f} % |")
    print("\n| flight | run | keyframes | loops accepted | false loops | revisits with a loop | ATE before | "
          "ATE after | after / before |\n|---|---|---|---|---|---|---|---|---|")
    print("\n".join(rows))
    print("\nrelative-pose error of the accepted (refined) loops against the ground truth, median:\n\n"
          "| flight | run | loops | PnP prior | render-refined |\n|---|---|---|---|---|")
    print("\n".join(loop_rows))
    print("\ntime per stage, seconds:\n\n| flight | run | " + " | ".join(STAGES) + " |\n|---|---|" +
          "---|" * len(STAGES))
    print("\n".join(stage_rows))
    print("\none injected false loop:\n\n| flight | wrong edge | consistency check | ATE after | with it | change |\n"
          "|---|---|---|---|---|---|")
    print("\n".join(inject_rows))


STAGES = ("validate", "descriptors", "search", "verification", "consistency", "registration", "graph", "adjustment")

if __name__ == "__main__":
    main()
