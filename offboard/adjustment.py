"""Gaussian adjustment (the paper's): after the pose graph, every Gaussian moves rigidly with the correction of the
keyframe that created it, ``T_new @ inv(T_old)`` of that keyframe's pose (both ``T_world_cam``), so that each
keyframe's view of its own Gaussians is unchanged."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from onboard.geometry.se3 import inverse, rot_to_quat
from onboard.splat.gaussians import GaussianMap
from onboard.submap.format import Submap


def _quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (w, x, y, z) quaternions a (4,) or (N, 4) and b (N, 4)."""
    aw, ax, ay, az = np.moveaxis(np.broadcast_to(a, b.shape), -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def move_gaussians(gaussians: GaussianMap, corrections: dict[int, np.ndarray]) -> GaussianMap:
    """A new map: each Gaussian of keyframe k moved by ``corrections[k]`` (4, 4) world-frame rigid transforms (means
    and rotations; scales, colors, opacities as they are). A keyframe without a correction stays."""
    means = gaussians.means.detach().numpy().astype(np.float64)
    quats = gaussians.quats.detach().numpy().astype(np.float64)
    ids = gaussians.keyframe_ids.numpy()
    for k, T in corrections.items():
        rows = ids == k
        if not rows.any():
            continue
        means[rows] = means[rows] @ T[:3, :3].T + T[:3, 3]
        quats[rows] = _quat_multiply(rot_to_quat(T[:3, :3]), quats[rows])
    dtype = gaussians.means.dtype
    return GaussianMap(torch.as_tensor(means, dtype=dtype), gaussians.log_scales.detach().clone(),
                       torch.as_tensor(quats, dtype=dtype), gaussians.colors.detach().clone(),
                       gaussians.logit_opacities.detach().clone(), gaussians.keyframe_ids.clone())


def adjust_submap(submap: Submap, optimized: dict[int, np.ndarray]) -> Submap:
    """The submap in the optimised frame: ``optimized`` maps its keyframe ids to their new T_world_cam (4, 4); its
    Gaussians follow their keyframes and its database holds the new poses (the odometry's stay as recorded)."""
    db = submap.keyframes
    new_poses = db.T_world_cam.copy()
    corrections = {}
    for row, k in enumerate(db.ids.tolist()):
        if k in optimized:
            corrections[k] = optimized[k] @ inverse(db.T_world_cam[row])
            new_poses[row] = optimized[k]
    return replace(submap, gaussians=move_gaussians(submap.gaussians, corrections),
                   keyframes=replace(db, T_world_cam=new_poses))
