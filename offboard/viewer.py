"""``lsg view``: a Gaussian map in the browser through viser (its Gaussian-splat renderer), with the trajectory and
the keyframe cameras.

The scene's up is the cameras' mean up (-y of the OpenCV camera axes), so that a flight looks level whatever its world
frame; the first view looks at the map's center from above the start of the trajectory.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np
import torch

from onboard.geometry.se3 import rot_to_quat
from onboard.splat.gaussians import GaussianMap
from onboard.splat.projection import quat_to_rotmat
from onboard.splat.ply import load_ply

MAX_FRUSTUMS = 100
FRUSTUM_FOV_DEG = 60.0


def map_and_trajectory(path: str | Path) -> tuple[Path, Optional[Path]]:
    """The map PLY and the trajectory to show for ``path``: a PLY (and no trajectory), or an ``lsg offboard run``
    output folder (its ``map.ply`` and ``trajectory.tum``)."""
    path = Path(path)
    if path.is_dir():
        ply = path / "map.ply"
        traj = path / "trajectory.tum"
        return ply, traj if traj.is_file() else None
    return path, None


def splat_arrays(gaussians: GaussianMap, max_gaussians: int) -> dict[str, np.ndarray]:
    """centers (N, 3), covariances (N, 3, 3) = R diag(s^2) R^T, rgbs (N, 3) in [0, 1], opacities (N, 1) of the map;
    the most opaque ``max_gaussians`` when it holds more."""
    with torch.no_grad():
        keep = np.arange(len(gaussians))
        opacities = gaussians.opacities.numpy()
        if len(keep) > max_gaussians:
            keep = np.sort(np.argsort(-opacities, kind="stable")[:max_gaussians])
        R = quat_to_rotmat(gaussians.rotations[torch.from_numpy(keep)].double()).numpy()
        s = gaussians.scales.numpy()[keep].astype(np.float64)
        cov = (R * (s ** 2)[:, None, :]) @ R.transpose(0, 2, 1)
        return {"centers": gaussians.means.numpy()[keep].astype(np.float32), "covariances": cov.astype(np.float32),
                "rgbs": gaussians.colors.numpy()[keep].clip(0, 1).astype(np.float32),
                "opacities": opacities[keep, None].astype(np.float32)}


def serve_map(gaussians: GaussianMap, poses: Optional[np.ndarray] = None, host: str = "0.0.0.0", port: int = 8080,
              max_gaussians: int = 2_000_000, verbose: bool = True):
    """A running viser server showing ``gaussians`` and, given ``poses`` (K, 4, 4) T_world_cam, the trajectory and
    up to 100 keyframe cameras. Returns the server (``.stop()`` it)."""
    import viser  # the viewer's dependency only

    server = viser.ViserServer(host=host, port=port, verbose=verbose)
    arrays = splat_arrays(gaussians, max_gaussians)
    server.scene.add_gaussian_splats("/map", **arrays)
    centers = arrays["centers"]
    center = np.median(centers, axis=0) if len(centers) else np.zeros(3)
    up = np.array([0.0, 0.0, 1.0])
    if poses is not None and len(poses):
        up = -poses[:, :3, 1].mean(axis=0)
        up /= max(np.linalg.norm(up), 1e-9)
        positions = poses[:, :3, 3]
        if len(positions) > 1:
            segments = np.stack([positions[:-1], positions[1:]], axis=1).astype(np.float32)
            server.scene.add_line_segments("/trajectory", segments, colors=(255, 140, 0), thickness=3.0,
                                           thickness_units="screen")
        step = max(1, len(poses) // MAX_FRUSTUMS)
        extent = float(np.ptp(positions, axis=0).max()) if len(positions) > 1 else 1.0
        for i in range(0, len(poses), step):
            server.scene.add_camera_frustum(f"/keyframes/{i:05d}", fov=np.radians(FRUSTUM_FOV_DEG), aspect=4 / 3,
                                            scale=max(0.02 * extent, 0.05), color=(30, 90, 255),
                                            wxyz=rot_to_quat(poses[i, :3, :3]), position=poses[i, :3, 3])
        start = positions[0]
    else:
        start = center - np.array([0.0, 0.0, 1.0])
    server.scene.set_up_direction(tuple(float(v) for v in up))
    spread = float(np.percentile(np.linalg.norm(centers - center, axis=1), 80)) if len(centers) else 1.0
    server.initial_camera.look_at = tuple(float(v) for v in center)
    server.initial_camera.up = tuple(float(v) for v in up)
    server.initial_camera.position = tuple(float(v) for v in start + up * max(spread, 0.5))
    return server
