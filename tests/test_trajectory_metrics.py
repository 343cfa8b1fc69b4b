import numpy as np
import pytest

from offboard.evaluation.trajectory_metrics import associate_and_align, ate, kitti_odometry_error, rpe
from onboard.geometry.se3 import make_pose, se3_exp, so3_exp


def _straight_drive(n=901, step_m=1.0):
    """Ground truth: driving 1 m per frame along z with a gentle curve; stamps every 0.1 s."""
    poses, T = [], np.eye(4)
    for _ in range(n):
        poses.append(T.copy())
        T = T @ make_pose(so3_exp([0, 0.002, 0]), [0, 0, step_m])
    return np.arange(n, dtype=np.int64) * 100_000_000, np.array(poses)


def test_known_offset_gives_known_ate():
    stamps, gt = _straight_drive(200)
    est = gt.copy()
    est[:, :3, 3] += [0.3, 0.0, 0.4]  # a constant 0.5 m offset
    assert ate(associate_and_align((stamps, est), (stamps, gt), "none"))["rmse"] == pytest.approx(0.5)
    assert ate(associate_and_align((stamps, est), (stamps, gt), "se3"))["rmse"] == pytest.approx(0.0, abs=1e-9)


def test_alternating_error_gives_its_rms():
    stamps, gt = _straight_drive(100)
    est = gt.copy()
    est[::2, 0, 3] += 0.2
    est[1::2, 0, 3] -= 0.2
    assert ate(associate_and_align((stamps, est), (stamps, gt), "none"))["rmse"] == pytest.approx(0.2)


def test_sim3_alignment_recovers_scale_and_rigid_motion():
    stamps, gt = _straight_drive(300)
    T = se3_exp([1.0, -2.0, 0.5, 0.1, 0.2, -0.3])
    est = T @ gt
    est[:, :3, 3] *= 0.5
    a = associate_and_align((stamps, est), (stamps, gt), "sim3")
    assert 1.0 / a.scale == pytest.approx(0.5, rel=1e-6) or a.scale == pytest.approx(2.0, rel=1e-6)
    assert ate(a)["rmse"] < 1e-6
    assert ate(associate_and_align((stamps, est), (stamps, gt), "se3"))["rmse"] > 10


def test_association_by_stamp_and_mismatch_error():
    stamps, gt = _straight_drive(100)
    a = associate_and_align((stamps[::2] + 1_000_000, gt[::2]), (stamps, gt), "none")
    assert len(a.stamps_ns) == 50 and ate(a)["rmse"] < 1e-9
    with pytest.raises(ValueError, match="same clock"):
        associate_and_align((stamps + 10**12, gt), (stamps, gt))


def _line(n=901, yaw_per_m_deg=0.0):
    """Straight 1 m steps along z, optionally turning about y by a constant rate."""
    poses, T = [], np.eye(4)
    for _ in range(n):
        poses.append(T.copy())
        T = T @ make_pose(so3_exp([0, np.radians(yaw_per_m_deg), 0]), [0, 0, 1.0])
    return np.array(poses)


def test_kitti_metric_of_a_one_percent_scale_drift():
    gt = _line()
    est = gt.copy()
    est[:, :3, 3] *= 1.01
    # As in the devkit, a segment ends at the first frame beyond L: 101 m for L = 100 with 1 m steps.
    k = kitti_odometry_error(gt, est, lengths_m=(100,))
    assert k["translation_pct"] == pytest.approx(1.01, rel=1e-9)
    assert k["rotation_deg_per_100m"] == pytest.approx(0.0, abs=1e-6)
    assert k["segments"] == len(range(0, 901 - 101, 10))
    full = kitti_odometry_error(gt, est)
    assert full["segments"] == sum(len(range(0, 901 - L - 1, 10)) for L in range(100, 900, 100))
    assert 1.0 < full["translation_pct"] < 1.011


def test_kitti_metric_of_a_yaw_drift():
    gt, est = _line(), _line(yaw_per_m_deg=0.01)
    k = kitti_odometry_error(gt, est, lengths_m=(100,))
    assert k["rotation_deg_per_100m"] == pytest.approx(1.01, rel=1e-6)


def test_kitti_metric_on_a_short_path():
    stamps, gt = _straight_drive(50)
    k = kitti_odometry_error(gt, gt)
    assert k["segments"] == 0 and k["translation_pct"] is None and "shorter" in k["note"]


def test_rpe_of_a_constant_step_error():
    stamps, gt = _straight_drive(100)
    est = gt.copy()
    est[:, 2, 3] = np.arange(100) * 1.1  # z only, plain steps (no rotation here)
    gt2 = gt.copy()
    gt2[:, :3, :3] = np.eye(3)
    gt2[:, 2, 3] = np.arange(100) * 1.0
    est[:, :3, :3] = np.eye(3)
    est[:, :2, 3] = 0
    gt2[:, :2, 3] = 0
    r = rpe(associate_and_align((stamps, est), (stamps, gt2), "none"), 1, "frames")
    assert r["translation_m"]["rmse"] == pytest.approx(0.1)
    assert r["rotation_deg"]["rmse"] == pytest.approx(0.0, abs=1e-9)
