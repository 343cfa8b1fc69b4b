"""The stereo-depth interface and its result (the backends depend on it: `sgbm.py`, `onnx_stereo.py`)."""
from __future__ import annotations

import abc
from dataclasses import dataclass

import cv2
import numpy as np

from ..config import StereoConfig
from ..geometry.camera import StereoCalibration


@dataclass
class DepthResult:
    """Stereo depth of the left image.

    depth: float32 (H, W) z-depth in meters, 0 = invalid. disparity: float32 (H, W) pixels
    (sub-pixel), 0 where invalid. valid: bool (H, W), the pixels that passed every check
    (matching, left-right consistency, speckle filter, depth limit).
    """

    depth: np.ndarray
    disparity: np.ndarray
    valid: np.ndarray


class StereoDepth(abc.ABC):
    """Rectified pair -> :class:`DepthResult`. Images uint8 HxW or HxWx3 RGB."""

    def __init__(self, cfg: StereoConfig, calibration: StereoCalibration):
        self.cfg = cfg
        self.calibration = calibration
        # Depths beyond the limit are invalid: the smallest disparity kept.
        self.min_disparity_px = calibration.intrinsics.fx * calibration.baseline_m / cfg.max_depth_m

    @abc.abstractmethod
    def disparity(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """Left-image disparity, float32 (H, W) pixels, <= 0 or NaN where the backend has no match."""

    def compute(self, left: np.ndarray, right: np.ndarray) -> DepthResult:
        if left.shape != right.shape:
            raise ValueError(f"left and right images differ in shape: {left.shape} vs {right.shape}")
        disp = self.disparity(left, right)
        valid = np.isfinite(disp) & (disp >= self.min_disparity_px)
        disp = np.where(valid, disp, 0.0).astype(np.float32)
        depth = np.zeros_like(disp)
        depth[valid] = self.calibration.intrinsics.fx * self.calibration.baseline_m / disp[valid]
        return DepthResult(depth, disp, valid)


def to_gray(img: np.ndarray) -> np.ndarray:
    return img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
