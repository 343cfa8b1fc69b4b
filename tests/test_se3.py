import numpy as np
import pytest

from onboard.geometry import se3


def test_so3_exp_known_rotation():
    R = se3.so3_exp([0.0, 0.0, np.pi / 2])
    np.testing.assert_allclose(R @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)


@pytest.mark.parametrize("phi", [[0.1, -0.2, 0.3], [1e-9, 0.0, 0.0], [0.0, np.pi - 1e-6, 0.0], [2.0, 1.0, -0.5]])
def test_so3_log_exp_round_trip(phi):
    phi = np.array(phi)
    np.testing.assert_allclose(se3.so3_log(se3.so3_exp(phi)), phi, atol=1e-6)


def test_se3_exp_log_round_trip_and_inverse():
    rng = np.random.default_rng(0)
    for _ in range(20):
        xi = rng.normal(size=6)
        xi[3:] *= 0.8
        T = se3.se3_exp(xi)
        assert se3.is_rigid(T)
        np.testing.assert_allclose(se3.se3_log(T), xi, atol=1e-9)
        np.testing.assert_allclose(se3.inverse(T) @ T, np.eye(4), atol=1e-12)


def test_se3_exp_pure_translation():
    np.testing.assert_allclose(se3.se3_exp([1.0, 2.0, 3.0, 0, 0, 0])[:3, 3], [1.0, 2.0, 3.0])


def test_quaternion_round_trip_and_convention():
    q = np.array([np.cos(0.25), 0.0, 0.0, np.sin(0.25)])  # 0.5 rad about z, (w, x, y, z)
    np.testing.assert_allclose(se3.quat_to_rot(q), se3.so3_exp([0, 0, 0.5]), atol=1e-12)
    rng = np.random.default_rng(1)
    for _ in range(20):
        R = se3.so3_exp(rng.normal(size=3))
        np.testing.assert_allclose(se3.quat_to_rot(se3.rot_to_quat(R)), R, atol=1e-12)


def test_interpolation_midpoint_and_ends():
    T0 = np.eye(4)
    T1 = se3.make_pose(se3.so3_exp([0, 0, 1.0]), [2.0, 0, 0])
    stamps = np.array([0, 1_000_000_000], dtype=np.int64)
    out = se3.interpolate_poses(stamps, np.stack([T0, T1]), np.array([0, 500_000_000, 1_000_000_000]))
    np.testing.assert_allclose(out[0], T0)
    np.testing.assert_allclose(out[2], T1, atol=1e-12)
    np.testing.assert_allclose(out[1][:3, 3], [1.0, 0, 0])
    assert se3.rotation_angle_deg(out[1][:3, :3]) == pytest.approx(np.degrees(0.5))


def test_interpolation_outside_range_is_an_error():
    with pytest.raises(ValueError, match="outside the pose range"):
        se3.interpolate_poses(np.array([0, 10]), np.stack([np.eye(4)] * 2), np.array([11]))
