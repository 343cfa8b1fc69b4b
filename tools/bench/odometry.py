"""Stereo odometry accuracy and latency on the two simulated flights (2 cores):

- urban: along the real KITTI 00 ground truth, first 1000 frames, 640x480 RGB, 10 Hz;
- drone: along the real EuRoC V1_02 ground truth, the whole flight, 640x480 gray, 20 Hz.

Prints ATE RMSE (SE(3)-aligned), the KITTI translational/rotational error and per-frame latency
(frame in -> pose out: p50 / p99 of non-keyframes and keyframes, sustained frames/s), with
keyframes built in line (``odometry.async_keyframes=false``), so that the figures do not depend on
thread timing; the onboard process builds them in the background (tools.bench.runtime). The odometry alone
(``gs.enabled=false``): the Gaussian map's figures are tools.bench.slam's. Results and
reports go to runs/bench_odometry/<flight>/.

    python -m tools.bench.odometry [--frames N] [key=value ...]   (N caps both flights, for a quick look; the
                                                                  overrides apply to both flights' configs)
"""
from __future__ import annotations

import argparse
from pathlib import Path

import cv2

from onboard.config import load_config
from tools.run_odometry import format_summary, run_odometry
from tools.sim.simulator import StereoSimulator

REPO = Path(__file__).resolve().parents[2]
FLIGHTS = {"urban (KITTI 00 path)": ("sim_urban.yaml", 1000), "drone (EuRoC V1_02 path)": ("sim_indoor.yaml", 1660)}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, help="cap the number of frames of each flight")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides for both flights")
    a = p.parse_args(argv)
    cv2.setNumThreads(2)
    rows = []
    for name, (config, frames) in FLIGHTS.items():
        n = min(frames, a.frames or frames)
        # keyframes built in line (not in the background): the estimator's accuracy, free of timing effects
        cfg = load_config(REPO / "configs" / config, [f"sim.trajectory.num_frames={n}", "odometry.async_keyframes=false",
                                                          "gs.enabled=false", *a.overrides])
        sim = StereoSimulator(cfg)
        out = REPO / "runs" / "bench_odometry" / config.removesuffix(".yaml")
        # rendering is not timed: the odometry's own clock measures each frame
        s = run_odometry(sim, cfg, out, total=len(sim), name=name)
        print(format_summary(s), flush=True)
        rows.append((name, s))
    print("\n| flight | frames | keyframes | ATE RMSE | KITTI drift | rotation | non-KF p50 / p99 | KF p50 | frames/s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, s in rows:
        lat = s["latency"]
        drift = "n/a" if s["kitti_translation_pct"] is None else f"{s['kitti_translation_pct']:.2f} %"
        rot = "n/a" if s["kitti_rotation_deg_per_100m"] is None else f"{s['kitti_rotation_deg_per_100m']:.2f} deg/100 m"
        print(f"| {name} | {s['frames']} | {s['keyframes']} | {s['ate_rmse_m']:.3f} m | {drift} | {rot} | "
              f"{lat['other_frames']['p50_ms']:.1f} / {lat['other_frames']['p99_ms']:.1f} ms | "
              f"{lat['keyframes']['p50_ms']:.0f} ms | {lat['frames_per_s']:.1f} |")


if __name__ == "__main__":
    main()
