import numpy as np
import pytest

from onboard.config import PriorPoseConfig, StereoConfig
from onboard.depth import SgbmStereo
from onboard.frontend.prior_pose import PriorPose, better_prior, estimate_prior_pose, register_depth, solve_pnp
from onboard.geometry.camera import PinholeIntrinsics
from onboard.geometry.se3 import inverse, make_pose, rotation_angle_deg, so3_exp, transform_points
from tools.sim.simulator import StereoSimulator

from .conftest import small_sim_config

INTR = PinholeIntrinsics(400.0, 400.0, 319.5, 239.5, 640, 480)


def _pose_error(T_est, T_true):
    d = inverse(T_true) @ T_est
    return np.linalg.norm(d[:3, 3]), rotation_angle_deg(d[:3, :3])


def _synthetic(n=300, outliers=0.3, noise_px=0.5, seed=0):
    rng = np.random.default_rng(seed)
    T_kf_cur = make_pose(so3_exp([0.02, -0.05, 0.01]), [0.3, -0.05, 0.8])
    uv_kf = rng.uniform([0, 0], [640, 480], (n, 2))
    pts_kf = INTR.unproject(uv_kf, rng.uniform(2.0, 25.0, n))
    pts_cur = transform_points(inverse(T_kf_cur), pts_kf)
    uv = INTR.project(pts_cur) + rng.normal(0, noise_px, (n, 2))
    bad = rng.random(n) < outliers
    uv[bad] = rng.uniform([0, 0], [640, 480], (bad.sum(), 2))
    return pts_kf, uv, T_kf_cur, bad


def test_pnp_recovers_a_known_pose_despite_outliers():
    pts, uv, T, bad = _synthetic()
    r = solve_pnp(pts, uv, INTR)
    t_err, r_err = _pose_error(r.T_kf_cur, T)
    assert r.method == "pnp" and t_err < 0.02 and r_err < 0.1
    assert abs(r.inliers - (~bad).sum()) <= 5
    assert 0.6 < r.quality <= 1.0


def test_pnp_needs_enough_points():
    pts, uv, _, _ = _synthetic(5, outliers=0.0)
    assert solve_pnp(pts, uv, INTR) is None
    with pytest.raises(ValueError):
        solve_pnp(pts, uv[:4], INTR)


@pytest.fixture(scope="module")
def two_sim_frames():
    # The full 640x480 rig: 0.27 m and 9 degrees between the two frames.
    sim = StereoSimulator(small_sim_config("sim_indoor", 200, ("rig.width=640", "rig.height=480", "rig.cx=319.5",
                                                                "rig.cy=239.5", "rig.fx=380.0", "rig.fy=380.0",
                                                                "sim.trajectory.start_s=12.0")))
    return sim.frame(0), sim.frame(6)


def test_gicp_registers_stereo_depth_clouds(two_sim_frames):
    f0, f1 = two_sim_frames
    T_true = inverse(f0.T_world_cam) @ f1.T_world_cam
    assert np.linalg.norm(T_true[:3, 3]) > 0.1  # the drone moved
    stereo = SgbmStereo(StereoConfig(), f0.calibration)
    d0, d1 = stereo.compute(f0.left, f0.right).depth, stereo.compute(f1.left, f1.right).depth
    cfg = PriorPoseConfig(gicp_pixel_stride=2)
    r = register_depth(d0, d1, f0.calibration.intrinsics, np.eye(4), cfg)
    t_err, r_err = _pose_error(r.T_kf_cur, T_true)
    assert r.method == "gicp" and t_err < 0.03 and r_err < 1.0 and r.quality > 0.5
    # The same with a wrong start far off converges less well: the check can fail.
    worse = register_depth(d0, d1, f0.calibration.intrinsics, make_pose(so3_exp([0, 0.6, 0]), [1.0, 0, 0]), cfg)
    assert _pose_error(worse.T_kf_cur, T_true)[0] > t_err


def test_few_pnp_inliers_fall_back_to_gicp(two_sim_frames):
    f0, f1 = two_sim_frames
    T_true = inverse(f0.T_world_cam) @ f1.T_world_cam
    intr = f0.calibration.intrinsics
    rng = np.random.default_rng(1)
    uv_kf = rng.uniform([0, 0], [intr.width, intr.height], (12, 2))
    pts = intr.unproject(uv_kf, np.full(12, 3.0))
    uv = rng.uniform([0, 0], [intr.width, intr.height], (12, 2))  # garbage matches
    cfg = PriorPoseConfig(gicp_pixel_stride=2)
    r = estimate_prior_pose(pts, uv, intr, f0.depth, f1.depth, cfg)
    assert r.method == "gicp"
    assert _pose_error(r.T_kf_cur, T_true)[0] < 0.005  # ground-truth depth: near exact


def test_one_decision_keeps_the_better_estimate_and_never_an_unconverged_gicp():
    cfg = PriorPoseConfig(min_inliers=30)
    strong = PriorPose(np.eye(4), "pnp", 40, 0.2)
    weak = PriorPose(np.eye(4), "pnp", 12, 0.1)
    good_gicp = PriorPose(np.eye(4), "gicp", 900, 0.7)
    failed_gicp = PriorPose(np.eye(4), "gicp", 50, 0.0)  # did not converge
    assert better_prior(strong, good_gicp, cfg) is strong  # enough PnP inliers: PnP stands
    assert better_prior(weak, good_gicp, cfg) is good_gicp
    assert better_prior(weak, failed_gicp, cfg) is weak
    assert better_prior(None, failed_gicp, cfg) is None
    assert better_prior(PriorPose(np.eye(4), "pnp", 12, 0.8), good_gicp, cfg).method == "pnp"  # higher quality
