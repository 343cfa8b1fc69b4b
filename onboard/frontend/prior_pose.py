"""Prior pose of the current frame relative to the latest keyframe (the paper's multi-modality
prior): PnP + RANSAC (SQPnP, then Levenberg-Marquardt refinement on the inliers) on keyframe 3D
points vs. current 2D keypoints; when too few inliers survive, GICP between the two frames' stereo
depth clouds (small_gicp: a maintained, pip-installable GICP with no heavy dependencies, fast on
CPU, also built for aarch64 companion computers).

Frames: keyframe points are in the keyframe camera frame; results are ``T_kf_cur``, the pose of
the current camera in the keyframe camera frame (OpenCV axes).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np
import small_gicp

from ..config import PriorPoseConfig
from ..geometry.camera import PinholeIntrinsics
from ..geometry.se3 import inverse, make_pose

MIN_PNP_POINTS = 6


@dataclass
class PriorPose:
    """A relative pose estimate and how much to trust it.

    method: 'pnp' or 'gicp'; inliers: PnP inlier count or GICP inlier points; quality in [0, 1]:
    PnP inlier ratio scaled down below 100 inliers, or the GICP inlier fraction (this is what
    MAVLink ``quality`` and the covariance will be derived from).
    """

    T_kf_cur: np.ndarray
    method: str
    inliers: int
    quality: float


def solve_pnp(points_kf: np.ndarray, uv_cur: np.ndarray, intr: PinholeIntrinsics,
              cfg: PriorPoseConfig = PriorPoseConfig()) -> Optional[PriorPose]:
    """points_kf (N, 3) keyframe-camera points, uv_cur (N, 2) their pixels in the current image.

    Returns None when there are too few points or RANSAC finds no model.
    """
    pts = np.ascontiguousarray(points_kf, dtype=np.float64).reshape(-1, 3)
    uv = np.ascontiguousarray(uv_cur, dtype=np.float64).reshape(-1, 2)
    if len(pts) != len(uv):
        raise ValueError(f"{len(pts)} points for {len(uv)} pixels")
    if len(pts) < MIN_PNP_POINTS:
        return None
    K = intr.K
    ok, rvec, tvec, inl = cv2.solvePnPRansac(pts, uv, K, None, iterationsCount=cfg.ransac_iterations,
                                             reprojectionError=cfg.reprojection_px, confidence=0.999,
                                             flags=cv2.SOLVEPNP_SQPNP)
    if not ok or inl is None or len(inl) < MIN_PNP_POINTS:
        return None
    inl = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(pts[inl], uv[inl], K, None, rvec, tvec)
    # Inliers again under the refined pose.
    proj, _ = cv2.projectPoints(pts, rvec, tvec, K, None)
    err = np.linalg.norm(proj.reshape(-1, 2) - uv, axis=1)
    n_in = int((err < cfg.reprojection_px).sum())
    T_cur_kf = make_pose(cv2.Rodrigues(rvec)[0], tvec.ravel())
    quality = (n_in / len(pts)) * min(1.0, n_in / 100.0)
    return PriorPose(inverse(T_cur_kf), "pnp", n_in, float(quality))


def depth_cloud(depth: np.ndarray, intr: PinholeIntrinsics, stride: int) -> np.ndarray:
    """Valid depth pixels (every ``stride``-th row and column) -> points (N, 3) in the camera frame."""
    d = depth[::stride, ::stride]
    v, u = np.nonzero(d > 0)
    uv = np.stack([u * stride, v * stride], axis=1).astype(np.float64)
    return intr.unproject(uv, d[v, u])


def register_depth(depth_kf: np.ndarray, depth_cur: np.ndarray, intr: PinholeIntrinsics,
                   T_kf_cur_init: np.ndarray = np.eye(4), cfg: PriorPoseConfig = PriorPoseConfig(),
                   num_threads: int = 2) -> Optional[PriorPose]:
    """GICP of the current frame's depth cloud onto the keyframe's; None when a cloud is empty."""
    target = depth_cloud(depth_kf, intr, cfg.gicp_pixel_stride)
    source = depth_cloud(depth_cur, intr, cfg.gicp_pixel_stride)
    if len(target) < 20 or len(source) < 20:
        return None
    tgt, tgt_tree = small_gicp.preprocess_points(target, downsampling_resolution=cfg.gicp_downsample_m,
                                                 num_threads=num_threads)
    src, _ = small_gicp.preprocess_points(source, downsampling_resolution=cfg.gicp_downsample_m,
                                          num_threads=num_threads)
    res = small_gicp.align(tgt, src, tgt_tree, init_T_target_source=np.asarray(T_kf_cur_init, np.float64),
                           registration_type="GICP", max_correspondence_distance=cfg.gicp_max_correspondence_m,
                           num_threads=num_threads, max_iterations=30)
    quality = res.num_inliers / max(src.size(), 1)
    return PriorPose(np.array(res.T_target_source), "gicp", int(res.num_inliers), float(quality) if res.converged else 0.0)


def better_prior(pnp: Optional[PriorPose], gicp: Optional[PriorPose],
                 cfg: PriorPoseConfig = PriorPoseConfig()) -> Optional[PriorPose]:
    """The one decision between a PnP pose and a GICP pose of the same frame (the odometry's and
    :func:`estimate_prior_pose`'s): PnP with at least ``cfg.min_inliers`` inliers stands; otherwise the one of higher
    quality, a GICP that did not converge (quality 0) never; None when neither exists."""
    if pnp is not None and pnp.inliers >= cfg.min_inliers:
        return pnp
    usable = [p for p in (pnp, gicp if gicp is not None and gicp.quality > 0 else None) if p is not None]
    return max(usable, key=lambda p: p.quality) if usable else None


def estimate_prior_pose(points_kf: np.ndarray, uv_cur: np.ndarray, intr: PinholeIntrinsics,
                        depth_kf: np.ndarray, depth_cur: np.ndarray, cfg: PriorPoseConfig = PriorPoseConfig(),
                        T_kf_cur_guess: np.ndarray = np.eye(4)) -> Optional[PriorPose]:
    """PnP first; GICP (started from the PnP pose if any, else the guess) when inliers are few, kept only when
    :func:`better_prior` says it beats the weak PnP."""
    pnp = solve_pnp(points_kf, uv_cur, intr, cfg)
    if pnp is not None and pnp.inliers >= cfg.min_inliers:
        return pnp
    gicp = register_depth(depth_kf, depth_cur, intr, pnp.T_kf_cur if pnp is not None else T_kf_cur_guess, cfg)
    return better_prior(pnp, gicp, cfg)
