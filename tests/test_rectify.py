import cv2
import numpy as np

from onboard.geometry.camera import PinholeIntrinsics, distort_points
from onboard.geometry.rectify import RawCamera, StereoRectifier
from onboard.geometry.se3 import inverse, make_pose, so3_exp, transform_points

K = np.array([[300.0, 0, 160.0], [0, 300.0, 120.0], [0, 0, 1]])
D = np.array([-0.2, 0.05, 0.001, -0.0005])


def _blob_image(uv, size=(240, 320)):
    yy, xx = np.mgrid[0:size[0], 0:size[1]]
    img = np.exp(-((xx - uv[0]) ** 2 + (yy - uv[1]) ** 2) / (2 * 2.0 ** 2))
    return (img * 250).astype(np.uint8)


def _centroid(img):
    yy, xx = np.mgrid[0:img.shape[0], 0:img.shape[1]]
    w = img.astype(np.float64)
    return np.array([(w * xx).sum() / w.sum(), (w * yy).sum() / w.sum()])


def test_rectified_rig_puts_a_point_on_one_row_at_the_right_disparity():
    intr = PinholeIntrinsics.from_K(K, 320, 240)
    # Right camera 0.12 m to the right, slightly rotated: an unrectified rig.
    T_left_right = make_pose(so3_exp([0.01, -0.02, 0.015]), [0.12, 0.003, -0.002])
    rect = StereoRectifier(RawCamera(intr, D), RawCamera(intr, D * 0.8), T_left_right)
    calib = rect.calibration
    assert abs(calib.baseline_m - np.linalg.norm(T_left_right[:3, 3])) < 1e-3
    p_left = np.array([[0.2, -0.1, 2.5]])
    p_right = transform_points(inverse(T_left_right), p_left)
    raw_l = distort_points(intr.project(p_left), K, D)[0]
    raw_r = distort_points(intr.project(p_right), K, D * 0.8)[0]
    rect_l, rect_r = rect.rectify(_blob_image(raw_l), _blob_image(raw_r))
    c_l, c_r = _centroid(rect_l), _centroid(rect_r)
    # Geometry: the point in the rectified left frame, projected with the rectified intrinsics.
    p_rect = transform_points(inverse(calib.T_raw_rect), p_left)
    expected = calib.intrinsics.project(p_rect)[0]
    np.testing.assert_allclose(c_l, expected, atol=0.3)
    assert abs(c_l[1] - c_r[1]) < 0.3
    disparity = calib.intrinsics.fx * calib.baseline_m / p_rect[0, 2]
    assert abs((c_l[0] - c_r[0]) - disparity) < 0.3


def test_already_rectified_rig_is_left_untouched():
    intr = PinholeIntrinsics.from_K(K, 320, 240)
    rect = StereoRectifier(RawCamera(intr, np.zeros(4)), RawCamera(intr, np.zeros(4)), make_pose(t=[0.5, 0, 0]))
    img = np.random.default_rng(0).integers(0, 255, (240, 320), dtype=np.uint8)
    out_l, _ = rect.rectify(img, img)
    assert out_l is img and rect.calibration.intrinsics == intr and rect.calibration.baseline_m == 0.5
