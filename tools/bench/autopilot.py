"""What the autopilot gets: the poses and velocities sent over MAVLink against the truth in MAVLink's local FRD frame.

The main job's flight (``configs/sim_indoor.yaml``: the real EuRoC V1_02 trajectory, camera 19 degrees down) is
flown through the onboard process twice:

- ``before``: the local frame as it was (the first body pose, with the camera taken as looking straight ahead:
  ``rig.T_body_cam`` the forward-camera default) and the velocity a two-pose difference
  (``mavlink.velocity_window_s=0``);
- ``after``: the defaults (the rig's real mounting, the velocity fit).

The truth: the ground-truth body pose (ground-truth camera pose and the rig's real mounting) in the gravity-aligned
local FRD frame of the first pose sent (origin there, z down along gravity, x the heading there). No alignment is
applied, as the autopilot applies none. Printed: horizontal and vertical position error (RMS), tilt and yaw error
(RMS), velocity error (RMS, body frame) and the sent velocity sigma (median).

    python -m tools.bench.autopilot [--runs 1]
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from onboard.config import FORWARD_CAMERA_T_BODY_CAM, load_config
from onboard.geometry.se3 import inverse, make_pose, quat_to_rot, rot_to_quat
from onboard.io.mcap_log import read_ground_truth
from onboard.runtime.mavlink_out import quaternion_to_euler, tilt
from tools.main_job import SilentProgress, fly_flight, render_or_reuse

REPO = Path(__file__).resolve().parents[2]
OUT = REPO / "runs" / "bench_autopilot"
VARIANTS = {"before": [f"rig.T_body_cam={json.dumps(FORWARD_CAMERA_T_BODY_CAM)}", "mavlink.velocity_window_s=0"],
            "after": []}


def true_local_bodies(log: Path, T_body_cam: np.ndarray, stamps_ns: np.ndarray) -> np.ndarray:
    """(N, 4, 4) ground-truth body poses at ``stamps_ns`` in the gravity-aligned local FRD frame of the first (the
    simulator's world has z up)."""
    gt_stamps, gt_cams = read_ground_truth(log)
    idx = np.clip(np.searchsorted(gt_stamps, stamps_ns), 0, len(gt_stamps) - 1)
    bodies = gt_cams[idx] @ inverse(T_body_cam)
    f = bodies[0][:3, 0].copy()
    f[2] = 0.0
    f /= np.linalg.norm(f)
    down = np.array([0.0, 0.0, -1.0])
    R_world_local = np.stack([f, np.cross(down, f), down], axis=1)
    T_local_world = inverse(make_pose(R_world_local, bodies[0][:3, 3]))
    return T_local_world @ bodies


def errors(out: Path, log: Path, T_body_cam_true: np.ndarray) -> dict:
    msgs = [json.loads(line) for line in (out / "mavlink_received.jsonl").read_text().splitlines()]
    odo = [m for m in msgs if m.get("mavpackettype") == "ODOMETRY" and m["quality"] >= 0]
    stamps = np.array([m["time_usec"] * 1000 for m in odo], np.int64)
    truth = true_local_bodies(log, T_body_cam_true, stamps)
    sent_p = np.array([[m["x"], m["y"], m["z"]] for m in odo])
    sent_R = np.array([quat_to_rot(np.array(m["q"])) for m in odo])
    d = sent_p - truth[:, :3, 3]
    tilt_err, yaw_err = [], []
    for R, T in zip(sent_R, truth):
        r, p, y = quaternion_to_euler(rot_to_quat(R))
        tr, tp, ty = quaternion_to_euler(rot_to_quat(T[:3, :3]))
        tilt_err.append(math.degrees(math.acos(np.clip((np.trace(tilt(r, p).T @ tilt(tr, tp)) - 1) / 2, -1, 1))))
        yaw_err.append(math.degrees((y - ty + math.pi) % (2 * math.pi) - math.pi))
    t = stamps / 1e9
    v_true_local = np.gradient(truth[:, :3, 3], t, axis=0)
    v_true = np.einsum("nji,nj->ni", truth[:, :3, :3], v_true_local)  # body frame
    v_sent = np.array([[m["vx"], m["vy"], m["vz"]] for m in odo])
    ok = np.isfinite(v_sent).all(axis=1)
    v_err = np.linalg.norm(v_sent[ok] - v_true[ok], axis=1)
    sigma = np.sqrt([m["velocity_covariance"][0] for m in odo if np.isfinite(m["velocity_covariance"][0])]) \
        if any(np.isfinite(m["velocity_covariance"][0]) for m in odo) else np.array([np.nan])
    rms = lambda a: float(np.sqrt(np.mean(np.square(a))))  # noqa: E731
    return {"poses": len(odo), "horizontal_m": rms(np.linalg.norm(d[:, :2], axis=1)), "vertical_m": rms(d[:, 2]),
            "tilt_deg": rms(tilt_err), "yaw_deg": rms(yaw_err), "velocity_mps": rms(v_err),
            "velocity_p95_mps": float(np.percentile(v_err, 95)), "velocity_sigma_mps": float(np.median(sigma))}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=1)
    p.add_argument("overrides", nargs="*", metavar="key.sub=value")
    a = p.parse_args(argv)
    config = str(REPO / "configs" / "sim_indoor.yaml")
    cfg = load_config(config, a.overrides)
    OUT.mkdir(parents=True, exist_ok=True)
    log = OUT / "flight.mcap"
    print(f"rendering / reusing: {render_or_reuse(cfg, log, SilentProgress)}", flush=True)
    rows = []
    for run in range(a.runs):
        for name, extra in VARIANTS.items():
            out = OUT / f"{name}_{run}"
            fly_flight(load_config(config, [*a.overrides, *extra]), config, [*a.overrides, *extra], log, out,
                       SilentProgress)
            e = errors(out, log, cfg.rig.T_body_cam_matrix)
            rows.append(f"| {name} | {run + 1} | {e['poses']} | {e['horizontal_m']:.3f} m | {e['vertical_m']:.3f} m | "
                        f"{e['tilt_deg']:.2f} deg | {e['yaw_deg']:.2f} deg | {e['velocity_mps']:.3f} m/s "
                        f"(p95 {e['velocity_p95_mps']:.3f}) | {e['velocity_sigma_mps']:.3f} m/s |")
    print("\n| poses sent | run | poses | horizontal error (RMS) | vertical | tilt | yaw | velocity error (RMS) | "
          "velocity sigma sent (median) |")
    print("|---|---|---|---|---|---|---|---|---|")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
