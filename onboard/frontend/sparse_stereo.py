"""Depth at a few pixels of a rectified stereo pair, cheaply: each left pixel is followed into the
right image by pyramidal Lucas-Kanade (OpenCV, forward-backward checked), and kept when it stays on
its row (rectified: a true match has the same v) with a positive disparity. About a millisecond for
two hundred points at 640x480, against ~20 ms for dense SGBM: what the frame-rate tracker uses to
give new corners a depth without waiting for a keyframe.
"""
from __future__ import annotations

import numpy as np

from .klt import KltTracker

STEREO_KLT = dict(window=11, levels=3, iterations=10)  # a rectified pair differs less than two frames: a cheaper search
from ..geometry.camera import StereoCalibration


def sparse_stereo_depth(left: np.ndarray, right: np.ndarray, uv: np.ndarray, calibration: StereoCalibration,
                        max_depth_m: float, guess_disparity_px: float | np.ndarray = 0.0,
                        tracker: KltTracker | None = None,
                        max_row_error_px: float = 1.0, min_disparity_px: float = 0.5) -> np.ndarray:
    """left, right: rectified (H, W) gray uint8; uv: (N, 2) left pixels -> (N,) float32 depth in meters, 0 where no
    match was found, off the row, the disparity under ``min_disparity_px`` or the depth over ``max_depth_m``.

    guess_disparity_px: where the search starts, one for all or (N,) one per pixel (e.g. the median disparity of
    points already tracked, or a dense depth's); the pyramid reaches a few tens of pixels around it. tracker: the
    KLT to use (default: an 11 px window, 10 steps a level).
    """
    uv = np.asarray(uv, dtype=np.float32).reshape(-1, 2)
    depth = np.zeros(len(uv), np.float32)
    if len(uv) == 0:
        return depth
    tracker = tracker or KltTracker(**STEREO_KLT)
    guess = np.broadcast_to(np.asarray(guess_disparity_px, np.float32), (len(uv),))
    start = uv - np.stack([guess, np.zeros_like(guess)], axis=1)
    tracks = tracker.track(left, uv, right, start)
    ok = tracks.ok.copy()
    disparity = np.where(ok, uv[:, 0] - tracks.uv[:, 0], 0.0)
    ok &= np.abs(np.where(ok, tracks.uv[:, 1] - uv[:, 1], np.inf)) <= max_row_error_px
    ok &= disparity >= min_disparity_px
    intr = calibration.intrinsics
    depth[ok] = intr.fx * calibration.baseline_m / disparity[ok]
    depth[depth > max_depth_m] = 0.0
    return depth
