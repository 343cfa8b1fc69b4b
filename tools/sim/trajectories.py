"""Camera trajectories for the simulator, in its world frame (z up, meters).

From a file (KITTI poses, EuRoC ground-truth csv, TUM), resampled to the rig's frame rate, or
procedural: ``loop`` (a closed circuit, driven a little more than once so that the start is
revisited) and ``survey`` (a lawn-mower pattern with the camera pitched down).
"""
from __future__ import annotations

import numpy as np

from onboard.config import Config, ConfigError, TrajectorySourceConfig
from onboard.geometry.se3 import interpolate_poses, make_pose
from onboard.io.trajectory_files import (read_euroc_groundtruth, read_kitti_poses, read_kitti_times,
                                          read_tum)

# KITTI's world is its first camera (x right, y down, z forward); the simulator's is z up.
R_SIM_KITTI = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def look_rotation(forward: np.ndarray, pitch_down_rad: float = 0.0) -> np.ndarray:
    """R_world_cam of a camera looking along ``forward`` (horizontal part), pitched down, no roll."""
    f = np.array([forward[0], forward[1], 0.0])
    f /= np.linalg.norm(f)
    right = np.array([f[1], -f[0], 0.0])
    z = np.cos(pitch_down_rad) * f + np.array([0.0, 0.0, -np.sin(pitch_down_rad)])
    y = np.cross(z, right)
    return np.stack([right, y, z], axis=1)


def _file_poses(cfg: Config, tr: TrajectorySourceConfig) -> tuple[np.ndarray, np.ndarray]:
    path = cfg.resolve_path(tr.path)
    if tr.format == "kitti":
        poses = read_kitti_poses(path)
        if tr.times_path:
            stamps = read_kitti_times(cfg.resolve_path(tr.times_path))
        else:
            stamps = np.arange(len(poses), dtype=np.int64) * int(round(1e9 / cfg.rig.rate_hz))
        A = make_pose(R_SIM_KITTI, [0.0, 0.0, tr.camera_height_m])
        poses = A @ poses
    elif tr.format == "euroc":
        stamps, poses = read_euroc_groundtruth(path)
    else:
        stamps, poses = read_tum(path)
    if tr.T_traj_cam is not None:
        poses = poses @ np.array(tr.T_traj_cam)
    if len(stamps) != len(poses):
        raise ConfigError(f"{path}: {len(poses)} poses but {len(stamps)} time stamps")
    return stamps, poses


def _loop(tr: TrajectorySourceConfig, rate_hz: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """A rounded-rectangle circuit of side ``size_m`` at ``altitude_m``, driven at ``speed_mps``."""
    side = tr.size_m
    r = side / 4
    pts = []
    for cx, cy, a0 in ((side / 2 - r, -side / 2 + r, -np.pi / 2), (side / 2 - r, side / 2 - r, 0.0),
                       (-side / 2 + r, side / 2 - r, np.pi / 2), (-side / 2 + r, -side / 2 + r, np.pi)):
        for a in np.linspace(a0, a0 + np.pi / 2, 40):
            pts.append([cx + r * np.cos(a), cy + r * np.sin(a)])
    pts = np.array(pts + [pts[0]])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    dist = (np.arange(n) * tr.speed_mps / rate_hz) % s[-1]
    return _along(pts, s, dist, tr.altitude_m, 0.0, rate_hz)


def _survey(tr: TrajectorySourceConfig, rate_hz: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Lawn-mower lines ``size_m`` long, 4 lines spaced size/4, semicircle turns, camera 35 deg down."""
    L, gap = tr.size_m, tr.size_m / 4
    pts = []
    for k in range(4):
        y = k * gap
        xs = np.linspace(0, L, 30) if k % 2 == 0 else np.linspace(L, 0, 30)
        pts += [[x, y] for x in xs]
        if k < 3:
            cx = L if k % 2 == 0 else 0.0
            sgn = 1.0 if k % 2 == 0 else -1.0
            for a in np.linspace(-np.pi / 2, np.pi / 2, 20)[1:-1]:
                pts.append([cx + sgn * gap / 2 * np.cos(a), y + gap / 2 + gap / 2 * np.sin(a)])
    pts = np.array(pts) - [L / 2, 1.5 * gap]
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    dist = np.minimum(np.arange(n) * tr.speed_mps / rate_hz, s[-1] - 1e-6)
    return _along(pts, s, dist, tr.altitude_m, np.radians(35.0), rate_hz)


def _along(pts, s, dist, altitude, pitch, rate_hz):
    xy = np.stack([np.interp(dist, s, pts[:, 0]), np.interp(dist, s, pts[:, 1])], axis=1)
    # Heading from a point a little ahead (smooth through the corners).
    ahead = np.stack([np.interp(dist + 1.0, s, pts[:, 0], period=s[-1]),
                      np.interp(dist + 1.0, s, pts[:, 1], period=s[-1])], axis=1)
    poses = np.array([make_pose(look_rotation(a - p, pitch), [p[0], p[1], altitude]) for p, a in zip(xy, ahead)])
    stamps = np.arange(len(dist), dtype=np.int64) * int(round(1e9 / rate_hz))
    return stamps, poses


def simulated_trajectory(cfg: Config) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(frame stamps_ns (N,), T_world_cam (N, 4, 4), path (M, 3) the world is built around)."""
    tr = cfg.sim.trajectory
    rate = cfg.rig.rate_hz
    n = tr.num_frames
    if tr.kind == "loop":
        stamps, poses = _loop(tr, rate, n)
        return stamps, poses, poses[:, :3, 3]
    if tr.kind == "survey":
        stamps, poses = _survey(tr, rate, n)
        return stamps, poses, poses[:, :3, 3]
    src_stamps, src_poses = _file_poses(cfg, tr)
    t0 = src_stamps[0] + int(round(tr.start_s * 1e9))
    query = t0 + np.arange(n, dtype=np.int64) * int(round(1e9 / rate))
    query = query[query <= src_stamps[-1]]
    if len(query) == 0:
        raise ConfigError(f"{tr.path}: start_s={tr.start_s} is past the end of the trajectory")
    poses = interpolate_poses(src_stamps, src_poses, query)
    # The world covers the flown part plus what the camera sees ahead of its last frame.
    span = (src_stamps >= t0 - 5e9) & (src_stamps <= query[-1] + 15e9)
    return query, poses, src_poses[span, :3, 3]
