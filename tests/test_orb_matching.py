"""ORB matching frame to frame near predicted positions, on a real simulator image moved by a known shift."""
import cv2
import numpy as np

from onboard.frontend.orb_matching import OrbMatcher, pairs_within
from tools.sim.simulator import StereoSimulator

from .test_odometry import _indoor


def test_pairs_within_finds_exactly_the_pairs_closer_than_the_radius():
    rng = np.random.default_rng(1)
    a = rng.uniform(0, 640, (300, 2)).astype(np.float32)
    b = rng.uniform(0, 640, (700, 2)).astype(np.float32)
    a[5] = np.nan  # not visible: matches nothing
    rows, cols = pairs_within(a, b, 40.0)
    brute = np.argwhere(((a[:, None] - b[None]) ** 2).sum(axis=2) < 40.0 ** 2)
    assert sorted(zip(rows.tolist(), cols.tolist())) == sorted(map(tuple, brute.tolist()))
    assert 5 not in rows


def test_points_are_matched_into_a_shifted_image_near_their_predictions():
    frame = next(iter(StereoSimulator(_indoor(1))))
    image = cv2.cvtColor(frame.left, cv2.COLOR_RGB2GRAY) if frame.left.ndim == 3 else frame.left
    shift = np.array([23.0, -11.0], np.float32)  # more than KLT's window
    moved = cv2.warpAffine(image, np.float32([[1, 0, shift[0]], [0, 1, shift[1]]]), image.shape[::-1])
    orb = OrbMatcher(features=800, radius_px=15.0)
    uv_a, desc_a = orb.detect(image)
    uv_b, desc_b = orb.detect(moved)
    assert len(uv_a) > 100 and desc_a.dtype == np.uint8 and desc_a.shape[1] == 32
    predicted = uv_a + shift + np.random.default_rng(0).normal(0, 4, uv_a.shape).astype(np.float32)
    rows_a, rows_b = orb.match(desc_a, predicted, uv_b, desc_b)
    err = np.linalg.norm(uv_b[rows_b] - (uv_a[rows_a] + shift), axis=1)
    # keypoints of coarser pyramid levels are placed to a pixel of their level (1.2^k): PnP + RANSAC takes it from here
    assert len(rows_a) > 0.3 * len(uv_a) and np.mean(err < 1.5) > 0.8 and np.mean(err < 3.0) > 0.9
    assert len(set(rows_b.tolist())) == len(rows_b)  # one point per keypoint
    # predicted far from where the points went: nothing within the radius to match
    far = orb.match(desc_a, uv_a - shift * 3, uv_b, desc_b)
    assert len(far[0]) < 0.05 * len(uv_a)
