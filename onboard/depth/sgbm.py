"""OpenCV semi-global matching: the default stereo-depth backend."""
from __future__ import annotations

import cv2
import numpy as np

from ..config import StereoConfig
from ..geometry.camera import StereoCalibration
from .stereo import StereoDepth, to_gray


class SgbmStereo(StereoDepth):
    """OpenCV semi-global matching, 3-way mode, on gray images.

    Left-right consistency is SGBM's own check (``disp12MaxDiff``), speckles are removed by its
    connected-component filter, disparities are sub-pixel (1/16 px).
    """

    def __init__(self, cfg: StereoConfig, calibration: StereoCalibration):
        super().__init__(cfg, calibration)
        bs = cfg.block_size
        self.matcher = cv2.StereoSGBM_create(
            minDisparity=0, numDisparities=cfg.num_disparities, blockSize=bs,
            P1=8 * bs * bs, P2=32 * bs * bs, disp12MaxDiff=cfg.lr_max_diff, preFilterCap=63,
            uniquenessRatio=cfg.uniqueness_ratio, speckleWindowSize=cfg.speckle_window,
            speckleRange=cfg.speckle_range, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)

    def disparity(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        raw = self.matcher.compute(to_gray(left), to_gray(right))
        return raw.astype(np.float32) / 16.0
