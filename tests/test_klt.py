import cv2
import numpy as np

from onboard.frontend.klt import KltTracker
from onboard.geometry.se3 import inverse, transform_points
from tools.sim.simulator import StereoSimulator

from .conftest import small_sim_config


def test_tracks_follow_the_true_motion_and_reject_occlusions():
    sim = StereoSimulator(small_sim_config("sim_indoor", 200, ("rig.width=640", "rig.height=480", "rig.cx=319.5",
                                                                "rig.cy=239.5", "rig.fx=380.0", "rig.fy=380.0",
                                                                "sim.trajectory.start_s=12.0")))
    f0, f1 = sim.frame(0), sim.frame(2)
    corners = cv2.goodFeaturesToTrack(f0.left, 400, 0.01, 8).reshape(-1, 2)
    tracks = KltTracker().track(f0.left, corners, f1.left)
    assert tracks.ok.mean() > 0.7
    # Where each corner truly went: its ground-truth depth, moved by the true relative pose.
    intr = f0.calibration.intrinsics
    ij = np.round(corners).astype(int)
    z = f0.depth[ij[:, 1], ij[:, 0]]
    p1 = transform_points(inverse(f1.T_world_cam) @ f0.T_world_cam, intr.unproject(corners, z))
    truth = intr.project(p1)
    err = np.linalg.norm(tracks.uv[tracks.ok] - truth[tracks.ok], axis=1)
    assert np.median(err) < 0.5 and np.mean(err < 2.0) > 0.9
    # Lost points are NaN and flagged.
    assert np.all(np.isnan(tracks.uv[~tracks.ok]))


def test_a_different_image_loses_most_tracks():
    rng = np.random.default_rng(0)
    a = cv2.GaussianBlur(rng.integers(0, 255, (240, 320), dtype=np.uint8), (0, 0), 2)
    b = cv2.GaussianBlur(rng.integers(0, 255, (240, 320), dtype=np.uint8), (0, 0), 2)
    pts = cv2.goodFeaturesToTrack(a, 200, 0.01, 5).reshape(-1, 2)
    assert KltTracker().track(a, pts, b).ok.mean() < 0.3
    assert KltTracker().track(a, np.zeros((0, 2)), b).ok.shape == (0,)
