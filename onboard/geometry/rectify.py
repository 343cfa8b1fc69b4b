"""Stereo rectification of an unrectified, distorted rig (OpenCV stereoRectify + remap maps)."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .camera import PinholeIntrinsics, StereoCalibration
from .se3 import make_pose


@dataclass(frozen=True)
class RawCamera:
    """One unrectified camera: intrinsics, radial-tangential coefficients (k1, k2, p1, p2[, k3])."""

    intrinsics: PinholeIntrinsics
    dist_coeffs: np.ndarray


def _already_rectified(left: RawCamera, right: RawCamera, T_left_right: np.ndarray) -> bool:
    """Same intrinsics, no distortion, no rotation, right camera purely along +x."""
    return (left.intrinsics == right.intrinsics and not np.any(left.dist_coeffs) and not np.any(right.dist_coeffs)
            and np.allclose(T_left_right[:3, :3], np.eye(3), atol=1e-9)
            and np.allclose(T_left_right[1:3, 3], 0.0, atol=1e-9) and T_left_right[0, 3] > 0)


class StereoRectifier:
    """Rectifies image pairs of a raw stereo rig; the remap tables are computed once.

    ``T_left_right`` is the pose of the raw right camera in the raw left camera frame (4, 4).
    ``alpha`` is OpenCV's free-scaling parameter: 0 keeps only valid pixels (default).
    """

    def __init__(self, left: RawCamera, right: RawCamera, T_left_right: np.ndarray, alpha: float = 0.0):
        size = (left.intrinsics.width, left.intrinsics.height)
        if (right.intrinsics.width, right.intrinsics.height) != size:
            raise ValueError("left and right cameras must have the same image size")
        T_left_right = np.asarray(T_left_right, dtype=np.float64)
        if _already_rectified(left, right, T_left_right):
            self.calibration = StereoCalibration(left.intrinsics, float(T_left_right[0, 3]))
            self._maps_left = self._maps_right = None
            return
        # OpenCV wants the transform that maps left-camera points into the right camera frame.
        T_right_left = np.linalg.inv(np.asarray(T_left_right, dtype=np.float64))
        R1, R2, P1, P2, _, _, _ = cv2.stereoRectify(
            left.intrinsics.K, np.asarray(left.dist_coeffs, np.float64),
            right.intrinsics.K, np.asarray(right.dist_coeffs, np.float64),
            size, T_right_left[:3, :3], T_right_left[:3, 3].reshape(3, 1),
            flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha)
        baseline = -P2[0, 3] / P2[0, 0]
        if not baseline > 0:
            raise ValueError(
                f"rectified baseline is {baseline:.4f} m: the right camera must be to the right of the left one")
        self.calibration = StereoCalibration(
            intrinsics=PinholeIntrinsics.from_K(P1[:3, :3], *size),
            baseline_m=float(baseline),
            T_raw_rect=make_pose(R1.T),  # R1 rotates raw-left coordinates into rectified-left ones
        )
        self._maps_left = cv2.initUndistortRectifyMap(
            left.intrinsics.K, left.dist_coeffs, R1, P1[:3, :3], size, cv2.CV_16SC2)
        self._maps_right = cv2.initUndistortRectifyMap(
            right.intrinsics.K, right.dist_coeffs, R2, P2[:3, :3], size, cv2.CV_16SC2)

    def rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Raw images (HxW or HxWx3 uint8) -> rectified images of the same shape."""
        if self._maps_left is None:
            return left, right
        return (cv2.remap(left, *self._maps_left, cv2.INTER_LINEAR),
                cv2.remap(right, *self._maps_right, cv2.INTER_LINEAR))
