"""Trajectory accuracy: ATE and RPE through evo, and the KITTI odometry metric.

Inputs are (stamps_ns (N,), T_world_cam (N, 4, 4)) pairs; estimate and ground truth are
associated by time stamp.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
from evo.core import metrics, sync
from evo.core.trajectory import PoseTrajectory3D

from onboard.geometry.se3 import inverse, rotation_angle_deg
from onboard.errors import InputError

KITTI_LENGTHS_M = (100, 200, 300, 400, 500, 600, 700, 800)
ALIGNMENTS = ("se3", "sim3", "none")


def to_evo(stamps_ns: np.ndarray, poses: np.ndarray) -> PoseTrajectory3D:
    return PoseTrajectory3D(poses_se3=[np.asarray(T, dtype=np.float64) for T in poses],
                            timestamps=np.asarray(stamps_ns, dtype=np.int64) / 1e9)


@dataclass
class Associated:
    """Estimate and ground truth at matched stamps (same length), the estimate aligned to the ground truth."""

    stamps_ns: np.ndarray
    gt: PoseTrajectory3D
    est: PoseTrajectory3D
    est_unaligned: PoseTrajectory3D
    alignment: str
    scale: float
    T_gt_est: np.ndarray


def associate_and_align(est: tuple[np.ndarray, np.ndarray], gt: tuple[np.ndarray, np.ndarray],
                        align: str = "se3", max_diff_s: float = 0.01) -> Associated:
    """Match stamps (within ``max_diff_s``) and align the estimate: SE(3), Sim(3) (Umeyama) or none."""
    if align not in ALIGNMENTS:
        raise InputError(f"align must be one of {ALIGNMENTS}, got {align!r}")
    try:
        traj_gt, traj_est = sync.associate_trajectories(to_evo(*gt), to_evo(*est), max_diff=max_diff_s)
        matched = traj_est.num_poses
    except sync.SyncException:
        matched = 0
    if matched < 3:
        raise InputError(f"only {matched} estimated poses match ground-truth stamps "
                         f"(within {max_diff_s} s): check that both files use the same clock")
    aligned = copy.deepcopy(traj_est)
    scale, T = 1.0, np.eye(4)
    if align != "none":
        R, t, s = aligned.align(traj_gt, correct_scale=align == "sim3")
        scale = float(s)
        T[:3, :3], T[:3, 3] = R, t
    stamps = np.round(traj_gt.timestamps * 1e9).astype(np.int64)
    return Associated(stamps, traj_gt, aligned, traj_est, align, scale, T)


def _stats(metric) -> dict[str, float]:
    s = metric.get_all_statistics()
    return {k: float(s[k]) for k in ("rmse", "mean", "median", "std", "min", "max")}


def ate(assoc: Associated) -> dict[str, float]:
    """Absolute trajectory error of the translation (meters), after the alignment."""
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((assoc.gt, assoc.est))
    return _stats(ape)


def ate_errors(assoc: Associated) -> np.ndarray:
    """Per-pose translation error (meters), (N,)."""
    return np.linalg.norm(assoc.gt.positions_xyz - assoc.est.positions_xyz, axis=1)


def rpe(assoc: Associated, delta: float = 1.0, unit: str = "frames") -> dict[str, dict[str, float]]:
    """Relative pose error over ``delta`` frames (unit 'frames') or meters (unit 'meters'):
    translation (m) and rotation (deg)."""
    u = metrics.Unit.frames if unit == "frames" else metrics.Unit.meters
    out = {}
    for name, rel in (("translation_m", metrics.PoseRelation.translation_part),
                      ("rotation_deg", metrics.PoseRelation.rotation_angle_deg)):
        m = metrics.RPE(rel, delta=delta, delta_unit=u, all_pairs=False)
        m.process_data((assoc.gt, assoc.est))
        out[name] = _stats(m)
    return out


def kitti_odometry_error(gt_poses: np.ndarray, est_poses: np.ndarray, step: int = 10,
                         lengths_m: tuple[int, ...] = KITTI_LENGTHS_M) -> dict:
    """The KITTI odometry benchmark's metric (its devkit's definition).

    For every ``step``-th first frame and every segment length L, the relative-pose error between
    the first frame and the first frame at least L meters further along the ground truth:
    translational error in % of L and rotational error in deg per 100 m, averaged over all
    segments. Poses are associated (N, 4, 4) arrays; no alignment is needed (relative poses).
    Returns ``segments = 0`` and None errors when the path is shorter than the shortest length.
    """
    gt_poses, est_poses = np.asarray(gt_poses), np.asarray(est_poses)
    if gt_poses.shape != est_poses.shape:
        raise ValueError("ground truth and estimate must be associated (same shape)")
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gt_poses[:, :3, 3], axis=0), axis=1))])
    t_errs, r_errs, per_len = [], [], {L: [] for L in lengths_m}
    inv_gt, inv_est = inverse(gt_poses), inverse(est_poses)
    for first in range(0, len(gt_poses), step):
        for L in lengths_m:
            last = int(np.searchsorted(dist, dist[first] + L, side="right"))  # devkit: first beyond L
            if last >= len(gt_poses):
                continue
            d_gt = inv_gt[first] @ gt_poses[last]
            d_est = inv_est[first] @ est_poses[last]
            err = inverse(d_est) @ d_gt
            t_e = np.linalg.norm(err[:3, 3]) / L
            r_e = rotation_angle_deg(err[:3, :3]) / L
            t_errs.append(t_e)
            r_errs.append(r_e)
            per_len[L].append(t_e)
    if not t_errs:
        return {"segments": 0, "translation_pct": None, "rotation_deg_per_100m": None,
                "path_length_m": float(dist[-1]),
                "note": f"path ({dist[-1]:.0f} m) is shorter than the shortest segment ({lengths_m[0]} m)"}
    return {"segments": len(t_errs), "translation_pct": 100.0 * float(np.mean(t_errs)),
            "rotation_deg_per_100m": 100.0 * float(np.mean(r_errs)), "path_length_m": float(dist[-1]),
            "translation_pct_by_length": {str(L): 100.0 * float(np.mean(v)) for L, v in per_len.items() if v}}
