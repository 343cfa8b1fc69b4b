"""The front end's relative pose of two stereo keyframes (LightGlue + PnP), as the odometry and loop closure use it."""
import numpy as np
import pytest

from onboard.config import FeatureConfig, PriorPoseConfig
from onboard.frontend.features import AlikedExtractor, LightGlueMatcher
from onboard.frontend.relative_pose import relative_pose
from onboard.geometry.se3 import inverse, rotation_angle_deg
from tools.sim.simulator import StereoSimulator

from .conftest import small_sim_config


@pytest.fixture(scope="module")
def two_keyframes():
    cfg = small_sim_config("sim_indoor", frames=12)
    sim = StereoSimulator(cfg)
    return cfg, sim.frame(0), sim.frame(10)


def _with_depth(features, depth, intr):
    uv = np.round(features.keypoints).astype(int)
    d = depth[uv[:, 1], uv[:, 0]]
    rows = np.nonzero(d > 0)[0]
    return features.select(rows), intr.unproject(features.keypoints[rows].astype(np.float64), d[rows])


def test_relative_pose_of_two_views_matches_the_ground_truth(two_keyframes):
    cfg, f0, f1 = two_keyframes
    intr = f0.calibration.intrinsics
    extractor, matcher = AlikedExtractor(FeatureConfig()), LightGlueMatcher(FeatureConfig())
    ref, points = _with_depth(extractor.extract(f0.left), f0.depth, intr)
    result = relative_pose(matcher, ref, points, extractor.extract(f1.left), intr, PriorPoseConfig())
    assert len(result.matches) >= 100 and result.inliers >= 80
    error = inverse(inverse(f0.T_world_cam) @ f1.T_world_cam) @ result.prior.T_kf_cur
    assert np.linalg.norm(error[:3, 3]) < 0.02 and rotation_angle_deg(error[:3, :3]) < 0.5


def test_relative_pose_needs_one_point_per_reference_keypoint(two_keyframes):
    cfg, f0, _ = two_keyframes
    intr = f0.calibration.intrinsics
    f = AlikedExtractor(FeatureConfig()).extract(f0.left)
    with pytest.raises(ValueError, match="points for"):
        relative_pose(LightGlueMatcher(FeatureConfig()), f, np.zeros((3, 3)), f, intr)
