"""Front-end stage timings on simulator frames at 640x480 (2 threads): KLT tracking with the
forward-backward check, PnP + RANSAC, GICP of stereo depth clouds, SGBM depth.

    python -m tools.bench.frontend
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from onboard.config import load_config
from onboard.depth import SgbmStereo
from onboard.frontend.klt import KltTracker
from onboard.frontend.prior_pose import register_depth, solve_pnp
from tools.bench.timing import median_p90_ms, print_stage_table
from tools.sim.simulator import StereoSimulator

REPO = Path(__file__).resolve().parents[2]


def main() -> None:
    cv2.setNumThreads(2)
    cfg = load_config(REPO / "configs" / "sim_indoor.yaml", ["sim.trajectory.start_s=12.0", "sim.trajectory.num_frames=10"])
    sim = StereoSimulator(cfg)
    f0, f1 = sim.frame(0), sim.frame(2)
    intr = f0.calibration.intrinsics
    stereo = SgbmStereo(cfg.stereo, f0.calibration)
    d0, d1 = stereo.compute(f0.left, f0.right).depth, stereo.compute(f1.left, f1.right).depth
    corners = cv2.goodFeaturesToTrack(f0.left, cfg.features.max_keypoints, 0.01, 8).reshape(-1, 2)
    klt = KltTracker()
    tracks = klt.track(f0.left, corners, f1.left)
    ij = np.round(corners).astype(int)
    z = d0[ij[:, 1], ij[:, 0]]
    use = tracks.ok & (z > 0)
    pts, uv = intr.unproject(corners[use], z[use]), tracks.uv[use]
    rows = [
        (f"SGBM depth ({cfg.stereo.num_disparities} disparities)", median_p90_ms(lambda: stereo.compute(f1.left, f1.right))),
        (f"KLT, {len(corners)} points, forward-backward", median_p90_ms(lambda: klt.track(f0.left, corners, f1.left))),
        (f"PnP RANSAC + refine, {use.sum()} points", median_p90_ms(lambda: solve_pnp(pts, uv, intr, cfg.prior_pose))),
        ("GICP of the two depth clouds", median_p90_ms(lambda: register_depth(d0, d1, intr, np.eye(4), cfg.prior_pose))),
    ]
    print_stage_table(rows, "stage (640x480, 2 threads)", digits=1)


if __name__ == "__main__":
    main()
