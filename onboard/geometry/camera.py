"""Pinhole intrinsics, radial-tangential distortion and the rectified stereo rig.

Camera frame: OpenCV (x right, y down, z forward). Pixel coordinates (u, v) have their origin at
the center of the top-left pixel.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np


@dataclass(frozen=True)
class PinholeIntrinsics:
    """Pinhole camera: focal lengths and principal point in pixels, image size in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        if not (self.fx > 0 and self.fy > 0 and self.width > 0 and self.height > 0):
            raise ValueError(f"invalid intrinsics {self}: focal lengths and size must be positive")

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int) -> "PinholeIntrinsics":
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    def project(self, p_cam: np.ndarray) -> np.ndarray:
        """Points (N, 3) in the camera frame -> pixels (N, 2); z must be > 0 to be meaningful."""
        p = np.asarray(p_cam, dtype=np.float64)
        z = p[:, 2]
        return np.stack([self.fx * p[:, 0] / z + self.cx, self.fy * p[:, 1] / z + self.cy], axis=1)

    def unproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) and z-depths (N,) -> points (N, 3) in the camera frame."""
        uv = np.asarray(uv, dtype=np.float64)
        d = np.asarray(depth, dtype=np.float64)
        return np.stack([(uv[:, 0] - self.cx) / self.fx * d, (uv[:, 1] - self.cy) / self.fy * d, d], axis=1)

    def scaled(self, factor: float) -> "PinholeIntrinsics":
        """Intrinsics of the image resized by ``factor`` (pixel-center convention kept)."""
        return PinholeIntrinsics(self.fx * factor, self.fy * factor, (self.cx + 0.5) * factor - 0.5,
                                 (self.cy + 0.5) * factor - 0.5, int(round(self.width * factor)),
                                 int(round(self.height * factor)))


def distort_points(uv_undistorted: np.ndarray, K: np.ndarray, dist_coeffs: np.ndarray) -> np.ndarray:
    """Apply radial-tangential distortion (k1, k2, p1, p2[, k3]) to ideal pixels (N, 2) -> (N, 2)."""
    uv = np.asarray(uv_undistorted, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    x = (uv[:, 0] - K[0, 2]) / K[0, 0]
    y = (uv[:, 1] - K[1, 2]) / K[1, 1]
    rays = np.stack([x, y, np.ones_like(x)], axis=1)
    px, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, np.asarray(dist_coeffs, np.float64))
    return px.reshape(-1, 2)


def undistort_points(uv_distorted: np.ndarray, K: np.ndarray, dist_coeffs: np.ndarray) -> np.ndarray:
    """Remove radial-tangential distortion from observed pixels (N, 2) -> ideal pixels (N, 2)."""
    uv = np.asarray(uv_distorted, dtype=np.float64).reshape(-1, 1, 2)
    K = np.asarray(K, dtype=np.float64)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    out = cv2.undistortPoints(uv, K, np.asarray(dist_coeffs, np.float64), None, K, criteria=criteria)
    return out.reshape(-1, 2)


@dataclass(frozen=True)
class StereoCalibration:
    """A rectified stereo rig: both images share ``intrinsics``; the right camera sits at
    +``baseline_m`` along the left camera's x axis.

    ``T_raw_rect`` maps the rectified left camera frame into the original (unrectified) left
    camera frame (identity for data that comes rectified); poses of the original camera become
    rectified-camera poses as ``T_world_raw @ T_raw_rect``.
    """

    intrinsics: PinholeIntrinsics
    baseline_m: float
    T_raw_rect: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        if not self.baseline_m > 0:
            raise ValueError(f"stereo baseline must be positive, got {self.baseline_m}")

    @property
    def T_left_right(self) -> np.ndarray:
        """(4, 4) pose of the right camera in the left camera frame."""
        T = np.eye(4)
        T[0, 3] = self.baseline_m
        return T

    def depth_from_disparity(self, disparity: np.ndarray) -> np.ndarray:
        """Disparity (pixels, HxW) -> z-depth in meters (float32, 0 where disparity <= 0)."""
        d = np.asarray(disparity, dtype=np.float32)
        depth = np.zeros_like(d)
        ok = d > 0
        depth[ok] = self.intrinsics.fx * self.baseline_m / d[ok]
        return depth
