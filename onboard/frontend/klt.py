"""Pyramidal Lucas-Kanade tracking of keyframe keypoints into the current image (OpenCV), with a
forward-backward check: the fast path for frames between keyframes, which pays no network."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..depth.stereo import to_gray


@dataclass
class KltTracks:
    """uv: float32 (N, 2) tracked positions in the current image (rows of lost points are NaN);
    ok: bool (N,) points that tracked forward, came back within ``fb_max_px`` and stayed inside."""

    uv: np.ndarray
    ok: np.ndarray


class KltTracker:
    """Tracks points from a reference image to new images (a window x window search window, 3 pyramid levels, at
    most ``iterations`` Gauss-Newton steps per level)."""

    def __init__(self, window: int = 21, levels: int = 3, fb_max_px: float = 1.0, iterations: int = 30):
        self.params = dict(winSize=(window, window), maxLevel=levels,
                           criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, iterations, 0.01))
        self.fb_max_px = fb_max_px

    def track(self, ref_image: np.ndarray, uv_ref: np.ndarray, image: np.ndarray,
              uv_guess: np.ndarray | None = None) -> KltTracks:
        """uv_ref (N, 2) pixels of the reference image -> their positions in ``image``.

        uv_guess (N, 2): predicted positions (e.g. from a motion model) where the search starts; without it the
        search starts at uv_ref, which loses points that move more than the pyramid reaches.
        """
        pts = np.ascontiguousarray(uv_ref, dtype=np.float32).reshape(-1, 1, 2)
        if len(pts) == 0:
            return KltTracks(np.zeros((0, 2), np.float32), np.zeros(0, bool))
        a, b = to_gray(ref_image), to_gray(image)
        if uv_guess is None:
            fwd, st1, _ = cv2.calcOpticalFlowPyrLK(a, b, pts, None, **self.params)
        else:
            start = np.ascontiguousarray(uv_guess, dtype=np.float32).reshape(-1, 1, 2).copy()
            fwd, st1, _ = cv2.calcOpticalFlowPyrLK(a, b, pts, start, flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                                                   **self.params)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(b, a, fwd, pts.copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                                                **self.params)
        fb = np.linalg.norm((back - pts).reshape(-1, 2), axis=1)
        uv = fwd.reshape(-1, 2)
        h, w = b.shape[:2]
        inside = (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
        ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < self.fb_max_px) & inside
        uv = uv.copy()
        uv[~ok] = np.nan
        return KltTracks(uv, ok)
