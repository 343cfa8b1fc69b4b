import numpy as np
import pytest

from onboard.geometry.camera import PinholeIntrinsics, StereoCalibration, distort_points, undistort_points

EUROC_K = np.array([[458.654, 0, 367.215], [0, 457.296, 248.375], [0, 0, 1.0]])
EUROC_D = np.array([-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05])


def test_project_unproject_round_trip():
    intr = PinholeIntrinsics(400.0, 410.0, 320.0, 240.0, 640, 480)
    p = np.array([[0.5, -0.2, 3.0], [-1.0, 0.7, 10.0]])
    uv = intr.project(p)
    np.testing.assert_allclose(uv[0], [400 * 0.5 / 3 + 320, 410 * -0.2 / 3 + 240])
    np.testing.assert_allclose(intr.unproject(uv, p[:, 2]), p)


def test_invalid_intrinsics_rejected():
    with pytest.raises(ValueError):
        PinholeIntrinsics(-1.0, 1.0, 0, 0, 10, 10)


def test_distortion_matches_the_radial_tangential_formula():
    x, y = 0.3, -0.2  # normalized ideal coordinates
    k1, k2, p1, p2 = EUROC_D
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    uv = np.array([[EUROC_K[0, 0] * x + EUROC_K[0, 2], EUROC_K[1, 1] * y + EUROC_K[1, 2]]])
    expected = [EUROC_K[0, 0] * xd + EUROC_K[0, 2], EUROC_K[1, 1] * yd + EUROC_K[1, 2]]
    np.testing.assert_allclose(distort_points(uv, EUROC_K, EUROC_D)[0], expected, atol=1e-9)


def test_undistort_inverts_distort():
    uv = np.stack(np.meshgrid(np.linspace(50, 700, 7), np.linspace(40, 440, 5)), -1).reshape(-1, 2)
    back = undistort_points(distort_points(uv, EUROC_K, EUROC_D), EUROC_K, EUROC_D)
    np.testing.assert_allclose(back, uv, atol=1e-3)


def test_stereo_depth_from_disparity():
    calib = StereoCalibration(PinholeIntrinsics(500.0, 500.0, 320, 240, 640, 480), 0.5)
    depth = calib.depth_from_disparity(np.array([[25.0, 0.0, -1.0]]))
    np.testing.assert_allclose(depth, [[10.0, 0.0, 0.0]])
    np.testing.assert_allclose(calib.T_left_right[:3, 3], [0.5, 0, 0])
    with pytest.raises(ValueError, match="baseline"):
        StereoCalibration(calib.intrinsics, -0.1)
