import numpy as np
import pytest

from onboard.geometry.se3 import inverse
from onboard.io.mcap_log import McapLogReader
from tools.sim.simulator import StereoSimulator
from tools.sim.trajectories import simulated_trajectory

from .conftest import small_sim_config


def _warp_right_to_left(frame):
    """Sample the right image at (u - f b / z, v) using the ground-truth depth of the left image."""
    import cv2

    h, w = frame.depth.shape
    intr, b = frame.calibration.intrinsics, frame.calibration.baseline_m
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    valid = frame.depth > 0
    disp = np.where(valid, intr.fx * b / np.maximum(frame.depth, 1e-3), 0).astype(np.float32)
    warped = cv2.remap(frame.right.astype(np.float32), uu - disp, vv, cv2.INTER_LINEAR)
    inside = valid & (uu - disp >= 1) & (uu - disp < w - 2)
    return warped, inside


@pytest.mark.parametrize("cfg_fixture", ["indoor_cfg", "urban_cfg"])
def test_ground_truth_depth_and_poses_agree_with_the_stereo_images(cfg_fixture, request):
    sim = StereoSimulator(request.getfixturevalue(cfg_fixture))
    f = sim.frame(2)
    warped, inside = _warp_right_to_left(f)
    left = f.left.astype(np.float32)
    assert inside.mean() > 0.3
    err = np.abs(warped - left)[inside]
    # Photometric consistency: only noise and edge pixels differ.
    assert np.median(err) < 4.0
    # A wrong baseline breaks it: the check can fail.
    f.calibration = type(f.calibration)(f.calibration.intrinsics, f.calibration.baseline_m * 1.5)
    bad, inside_bad = _warp_right_to_left(f)
    assert np.median(np.abs(bad - left)[inside_bad]) > 1.5 * np.median(err)


def test_deterministic_for_a_seed(indoor_cfg):
    a = StereoSimulator(indoor_cfg).frame(3)
    b = StereoSimulator(indoor_cfg).frame(3)
    np.testing.assert_array_equal(a.left, b.left)
    np.testing.assert_array_equal(a.depth, b.depth)
    other = small_sim_config("sim_indoor", 6, ("sim.seed=5",))
    c = StereoSimulator(other).frame(3)
    assert np.abs(c.left.astype(int) - a.left.astype(int)).mean() > 5


def test_images_are_textured_like_photographs(urban_cfg):
    f = StereoSimulator(urban_cfg).frame(0)
    assert f.left.shape == (120, 160, 3) and f.left.dtype == np.uint8
    gray = f.left.mean(axis=2)
    gy, gx = np.gradient(gray)
    assert np.mean(np.hypot(gx, gy)) > 3.0  # not flat colors
    assert (f.depth == 0).mean() > 0.02  # some sky
    assert f.depth.max() > 30.0


def test_kitti_trajectory_is_resampled_and_rides_above_the_ground(urban_cfg):
    stamps, poses, _ = simulated_trajectory(urban_cfg)
    assert np.all(np.diff(stamps) == 100_000_000)
    sim = StereoSimulator(urban_cfg)
    xy = poses[:, :2, 3]
    height = poses[:, 2, 3] - sim.world.ground.height_at(xy[:, 0], xy[:, 1])
    np.testing.assert_allclose(height, 1.65, atol=0.2)


@pytest.mark.parametrize("kind", ["loop", "survey"])
def test_procedural_trajectories(kind):
    cfg = small_sim_config("sim_urban", 400, (f"sim.trajectory.kind={kind}", "sim.trajectory.path=null",
                                              "sim.trajectory.speed_mps=8.0", "sim.trajectory.altitude_m=10.0"))
    stamps, poses, _ = simulated_trajectory(cfg)
    assert len(poses) == 400 and np.allclose(poses[:, 2, 3], 10.0)
    step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert np.all(step < 0.81) and np.median(step) == pytest.approx(0.8, rel=0.02)
    for T in poses[::50]:
        R = T[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    if kind == "loop":
        # More than a lap: the start is revisited (a loop closure candidate).
        d = np.linalg.norm(poses[200:, :3, 3] - poses[0, :3, 3], axis=1)
        assert d.min() < 1.0
        assert np.linalg.norm(inverse(poses[0]) @ poses[200 + int(d.argmin())] - np.eye(4)) < 0.2
    else:
        assert poses[0, 2, 2] < -0.5  # pitched down


def test_recorded_log_reads_back(indoor_log, indoor_cfg):
    r = McapLogReader(indoor_log)
    frames = list(r)
    assert len(frames) == 6 and r.skipped.count == 0 and r.channels == 1
    sim = StereoSimulator(indoor_cfg)
    np.testing.assert_array_equal(frames[4].left, sim.frame(4).left)
    np.testing.assert_allclose(frames[4].T_world_cam, sim.poses[4], atol=1e-12)
    assert frames[4].depth is not None and frames[4].depth.min() > 0  # a room: no sky


def test_motion_blur_and_exposure_effects():
    base = small_sim_config("sim_urban", 4, ("sim.trajectory.start_s=20.0", "sim.sensor.noise_sigma=0.0"))
    blurred = small_sim_config("sim_urban", 4, ("sim.trajectory.start_s=20.0", "sim.sensor.noise_sigma=0.0",
                                                 "sim.sensor.motion_blur_samples=4", "sim.sensor.exposure_time_s=0.08"))
    a, b = StereoSimulator(base).frame(2), StereoSimulator(blurred).frame(2)
    sharp = lambda img: np.abs(np.diff(img.astype(np.float32).mean(axis=2), axis=1)).mean()  # noqa: E731
    assert sharp(b.left) < 0.9 * sharp(a.left)  # the car moves ~1 m in 80 ms: visibly blurred
    np.testing.assert_array_equal(a.depth, b.depth)  # ground truth stays at the frame's stamp
    bright = small_sim_config("sim_urban", 40, ("sim.trajectory.start_s=20.0", "sim.sensor.noise_sigma=0.0",
                                                 "sim.sensor.exposure_variation=0.3"))
    sim = StereoSimulator(bright)
    means = [sim.frame(i).left.mean() for i in (0, 10, 20, 30)]
    assert np.ptp(means) > 5.0


def test_trajectory_from_a_tum_file(tmp_path):
    from onboard.io.trajectory_files import write_tum
    from tools.sim.trajectories import look_rotation
    from onboard.geometry.se3 import make_pose

    stamps = np.arange(50, dtype=np.int64) * 200_000_000
    poses = np.array([make_pose(look_rotation([1.0, 0.0, 0.0]), [0.2 * i, 0.0, 1.5]) for i in range(50)])
    write_tum(tmp_path / "t.tum", stamps, poses)
    cfg = small_sim_config("sim_indoor", 30, (f"sim.trajectory.path={tmp_path / 't.tum'}", "sim.trajectory.format=tum",
                                              "sim.trajectory.T_traj_cam=null"))
    s, p, _ = simulated_trajectory(cfg)
    assert len(s) == 30 and np.all(np.diff(s) == 50_000_000)  # resampled to the rig's 20 Hz
    np.testing.assert_allclose(p[:, 0, 3], 0.05 * np.arange(30), atol=1e-9)
    f = StereoSimulator(cfg).frame(5)
    assert f.depth.min() > 0
