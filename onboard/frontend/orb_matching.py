"""ORB keypoints matched frame to frame near their predicted positions (OpenCV): the frame-rate
tracker's mode for scenes where KLT loses its points.

KLT follows a small window: where the image changes more than that between two frames (a road
seen at a grazing angle from a car at 8 m/s moves 80-90 px a frame at 10 Hz and shears), it keeps
few points even from a perfect prediction. ORB keypoints are detected on an image pyramid and
described by binary tests (upright here: between two frames the camera hardly rolls); each point
of the previous frame is matched to the keypoints of the new one within ``radius_px`` of where its
3D point projects under the predicted pose (Hamming distance, Lowe's ratio test, one point per
keypoint). No network: about 10 ms a frame at 640x480 on 2 cores.
"""
from __future__ import annotations

import cv2
import numpy as np

from ..depth.stereo import to_gray


class OrbMatcher:
    """Upright ORB keypoints of an image, and guided matching of descriptors between two frames."""

    def __init__(self, features: int = 2500, radius_px: float = 40.0, max_hamming: int = 64, ratio: float = 0.8):
        self.orb = cv2.ORB_create(features, scaleFactor=1.2, nlevels=8, fastThreshold=10)
        self.radius_px = radius_px
        self.max_hamming = max_hamming
        self.ratio = ratio
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)

    def detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) gray or RGB uint8 -> (uv (M, 2) float32 pixels, descriptors (M, 32) uint8), strongest first."""
        gray = to_gray(image)
        keypoints = sorted(self.orb.detect(gray, None), key=lambda k: -k.response)
        for k in keypoints:
            k.angle = 0.0
        keypoints, desc = self.orb.compute(gray, keypoints)
        if desc is None or not keypoints:
            return np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8)
        return np.array([k.pt for k in keypoints], np.float32), desc

    def match(self, desc_prev: np.ndarray, predicted_uv: np.ndarray, uv: np.ndarray, desc: np.ndarray,
              widen: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """desc_prev (N, 32) of points predicted at predicted_uv (N, 2) (NaN: not visible) against the keypoints
        (uv (M, 2), desc (M, 32)) of the new frame, within ``widen`` x ``radius_px`` -> (rows into the N points, rows
        into the M keypoints)."""
        if len(desc_prev) == 0 or len(desc) < 2:
            return np.zeros(0, int), np.zeros(0, int)
        near = np.zeros((len(desc_prev), len(desc)), np.uint8)
        rows, cols = pairs_within(predicted_uv, uv, widen * self.radius_px)
        near[rows, cols] = 1
        pairs = self._matcher.knnMatch(desc_prev, desc, k=2, mask=near)
        best: dict[int, tuple[float, int]] = {}  # keypoint -> (distance, point): one point per keypoint
        for i, m in enumerate(pairs):
            if not m or m[0].distance > self.max_hamming:
                continue
            if len(m) > 1 and m[0].distance > self.ratio * m[1].distance:
                continue
            j = m[0].trainIdx
            if j not in best or m[0].distance < best[j][0]:
                best[j] = (m[0].distance, i)
        cur = np.fromiter(best.keys(), int, len(best))
        prev = np.fromiter((i for _, i in best.values()), int, len(best))
        return prev, cur


def pairs_within(a: np.ndarray, b: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """All (i, j) with |a_i - b_j| < radius, a (N, 2) (rows with NaN match nothing), b (M, 2): the points of b
    bucketed in cells of the radius' size, each point of a compared with the 3 x 3 cells around its own."""
    visible = np.nonzero(np.isfinite(a).all(axis=1))[0]
    if len(visible) == 0 or len(b) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    cell_b = np.floor(b / radius).astype(np.int64)
    cell_a = np.floor(a[visible] / radius).astype(np.int64)
    lo = min(cell_a[:, 1].min(), cell_b[:, 1].min()) - 1
    span = max(cell_a[:, 1].max(), cell_b[:, 1].max()) - lo + 2
    key_b = cell_b[:, 0] * span + (cell_b[:, 1] - lo)
    order = np.argsort(key_b, kind="stable")
    sorted_keys = key_b[order]
    rows, cols = [], []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            key = (cell_a[:, 0] + dx) * span + (cell_a[:, 1] + dy - lo)
            start = np.searchsorted(sorted_keys, key, "left")
            count = np.searchsorted(sorted_keys, key, "right") - start
            r = np.repeat(np.arange(len(visible)), count)
            offsets = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
            rows.append(r)
            cols.append(order[np.repeat(start, count) + offsets])
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    close = ((a[visible[rows]] - b[cols]) ** 2).sum(axis=1) < radius ** 2
    return visible[rows[close]], cols[close]
