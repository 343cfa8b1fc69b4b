"""``lsg odometry``: the stereo odometry (with the Gaussian map unless ``gs.enabled=false``, mapped in the frame's
call) over a whole sequence -> TUM + KITTI trajectories, per-frame log, the map (the flight folder ``flight/``: its submaps'
Gaussians and keyframes), the mapping keyframes' poses (``keyframes.tum``), evaluation report when the sequence has
ground truth, and latency figures."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable, Iterable, Optional

import numpy as np

from onboard.config import Config
from onboard.frontend.odometry import OdometryResult
from onboard.io.frames import StereoFrame
from onboard.io.trajectory_files import write_kitti_poses, write_kitti_times, write_tum
from onboard.pipeline import SlamEstimator
from onboard.errors import InputError


def latency_summary(results: list[OdometryResult]) -> dict:
    """p50 / p99 compute latency (ms) of keyframes, other frames and all, and the sustained rate."""

    def stats(values: list[float]) -> dict:
        if not values:
            return {"frames": 0, "p50_ms": None, "p99_ms": None}
        ms = np.asarray(values) * 1e3
        return {"frames": len(ms), "p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
                "mean_ms": float(ms.mean())}

    lat = [r.latency_s for r in results]
    summary = {
        "all": stats(lat),
        "keyframes": stats([r.latency_s for r in results if r.is_keyframe]),
        "other_frames": stats([r.latency_s for r in results if not r.is_keyframe]),
    }
    summary["frames_per_s"] = float(len(lat) / max(sum(lat), 1e-9))
    return summary


def run_odometry(frames: Iterable[StereoFrame], cfg: Config, out_dir: str | Path, total: Optional[int] = None,
                 progress: Optional[Callable[[int, int], None]] = None, name: str = "odometry") -> dict:
    """Run :class:`SlamEstimator` (mapping in line) over ``frames``; write ``trajectory.tum``, ``trajectory_kitti.txt`` +
    ``times.txt``, ``frames.jsonl``, ``summary.json`` and, with ground truth, ``report/``. Returns the summary."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    odometry: Optional[SlamEstimator] = None
    results: list[OdometryResult] = []
    gt_stamps, gt_poses = [], []
    with open(out / "frames.jsonl", "w") as log:
        for frame in frames:
            if odometry is None:
                initial = frame.T_world_cam if frame.T_world_cam is not None else np.eye(4)
                odometry = SlamEstimator(cfg, calibration=frame.calibration, initial_pose=initial, live=False,
                                         flight_dir=out / "flight")
            r = odometry.process(frame)
            results.append(r)
            if frame.T_world_cam is not None:
                gt_stamps.append(frame.stamp_ns)
                gt_poses.append(frame.T_world_cam)
            log.write(json.dumps({"index": r.index, "stamp_ns": r.stamp_ns, "method": r.method, "quality": r.quality,
                                  "keyframe": r.is_keyframe, "inliers": r.inliers, "tracked": r.tracked,
                                  "reset_counter": r.reset_counter, "latency_ms": r.latency_s * 1e3}) + "\n")
            if progress:
                progress(len(results), total or len(results))
    store = odometry.close() if odometry is not None else {}
    if not results:
        raise InputError("the sequence yielded no frame")
    posed = [r for r in results if r.posed]  # frames the odometry could not pose have no pose in the trajectory
    stamps = np.array([r.stamp_ns for r in posed], dtype=np.int64)
    poses = np.stack([r.T_world_cam for r in posed])
    write_tum(out / "trajectory.tum", stamps, poses)
    write_kitti_poses(out / "trajectory_kitti.txt", poses)
    write_kitti_times(out / "times.txt", stamps)
    mapped = [o for o in (odometry.outcomes if odometry is not None else []) if not o.skipped]
    if mapped:
        write_tum(out / "keyframes.tum", np.array([o.stamp_ns for o in mapped], np.int64),
                  np.stack([o.T_world_cam for o in mapped]))
    summary = {
        "name": name,
        "frames": len(results),
        "keyframes": odometry.stats.keyframes,
        "keyframes_dropped": odometry.stats.keyframes_dropped,
        "keyframe_reasons": dict(odometry.stats.keyframe_reasons),
        "gicp_fallbacks": odometry.stats.gicp,
        "reinitialisations": odometry.reset_counter,
        "latency": latency_summary(results),
        "stage_ms_per_frame": {k: v * 1e3 / len(results) for k, v in odometry.stats.stage_s.items()},
        "mapping": odometry.mapping_status(),
        "map": store,
    }
    if gt_poses:
        from offboard.evaluation.report import evaluate_trajectory, write_report

        report, assoc = evaluate_trajectory((stamps, poses), (np.array(gt_stamps), np.stack(gt_poses)),
                                            align="se3", name=name)
        paths = write_report(report, assoc, out / "report")
        summary["ate_rmse_m"] = report["ate_m"]["rmse"]
        summary["kitti_translation_pct"] = report["kitti"]["translation_pct"]
        summary["kitti_rotation_deg_per_100m"] = report["kitti"]["rotation_deg_per_100m"]
        summary["path_length_m"] = report["kitti"]["path_length_m"]
        summary["report"] = str(paths["markdown"])
        summary["plot"] = str(paths["plot"])
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def format_summary(s: dict) -> str:
    lat = s["latency"]
    lines = [f"{s['name']}: {s['frames']} frames, {s['keyframes']} keyframes, {s['gicp_fallbacks']} GICP fallbacks, "
             f"{s['reinitialisations']} re-initialisations"]
    if s.get("keyframe_reasons"):
        lines.append("  keyframes made for: " + ", ".join(f"{k} {v}" for k, v in s["keyframe_reasons"].items()))
    if "ate_rmse_m" in s:
        kitti = s["kitti_translation_pct"]
        lines.append(f"  ATE RMSE {s['ate_rmse_m']:.3f} m; KITTI drift "
                     f"{'n/a' if kitti is None else f'{kitti:.2f} %'} over {s['path_length_m']:.0f} m")
    other, kf = lat["other_frames"], lat["keyframes"]
    if other["frames"]:
        lines.append(f"  latency non-keyframes p50 {other['p50_ms']:.1f} / p99 {other['p99_ms']:.1f} ms; "
                     f"keyframes p50 {kf['p50_ms']:.0f} / p99 {kf['p99_ms']:.0f} ms; "
                     f"{lat['frames_per_s']:.1f} frames/s sustained")
    lines.append("  per frame: " + ", ".join(f"{k} {v:.1f} ms" for k, v in s["stage_ms_per_frame"].items()))
    m = s.get("mapping")
    if m:
        lines.append(f"  Gaussian map: {m['processed']} mapping keyframes ({m['tracked']} tracked, {m['rejected']} "
                     f"rejected, {m['skipped']} skipped), {m['gaussians']} Gaussians in the last submap; "
                     f"{s['map'].get('submaps', 0)} submaps ({s['map'].get('disk_mb', 0)} MB) -> "
                     f"{s['map'].get('flight_dir')}")
    return "\n".join(lines)
