"""Sparse stereo depth (KLT left -> right) against the simulator's ground-truth depth."""
import cv2
import numpy as np

from onboard.frontend.sparse_stereo import sparse_stereo_depth
from tools.sim.simulator import StereoSimulator

from .test_odometry import _indoor


def test_sparse_stereo_depth_matches_the_ground_truth_and_rejects_what_it_cannot_match():
    frame = next(iter(StereoSimulator(_indoor(1))))
    left, right = frame.left, frame.right
    corners = cv2.goodFeaturesToTrack(left, 200, 0.01, 8, blockSize=7).reshape(-1, 2)
    truth = frame.depth[np.rint(corners[:, 1]).astype(int), np.rint(corners[:, 0]).astype(int)]
    guess = frame.calibration.intrinsics.fx * frame.calibration.baseline_m / np.median(truth[truth > 0])
    depth = sparse_stereo_depth(left, right, corners, frame.calibration, 30.0, guess)
    ok = (depth > 0) & (truth > 0)
    assert ok.sum() > 0.6 * len(corners)
    rel = np.abs(depth[ok] - truth[ok]) / truth[ok]
    # corners sit on depth edges, where the nearest ground-truth pixel may be the other surface
    assert np.median(rel) < 0.02 and np.mean(rel < 0.1) > 0.85
    # a right image of noise matches nothing that stays on its row with a consistent disparity
    noise = np.random.default_rng(0).integers(0, 255, right.shape, dtype=np.uint8)
    assert (sparse_stereo_depth(left, noise, corners, frame.calibration, 30.0, guess) > 0).mean() < 0.1
    assert sparse_stereo_depth(left, right, np.zeros((0, 2)), frame.calibration, 30.0).shape == (0,)
