import numpy as np
import pytest

from onboard.geometry.camera import PinholeIntrinsics, StereoCalibration
from onboard.geometry.se3 import se3_exp
from onboard.io.errors import DatasetError
from onboard.io.frames import StereoFrame
from onboard.io.kitti import KittiReader, read_kitti_calib, write_kitti

KITTI00_CALIB = """P0: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 0.000000000000e+00 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P1: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.861448000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P2: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 4.538225000000e+01 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 -1.130887000000e-01 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 3.779761000000e-03
P3: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.372877000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 2.369057000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 4.915215000000e-03
"""


def _frames(n=4, color=False):
    rng = np.random.default_rng(0)
    calib = StereoCalibration(PinholeIntrinsics(60.0, 60.0, 31.5, 23.5, 64, 48), 0.54)
    shape = (48, 64, 3) if color else (48, 64)
    return [StereoFrame(i, 1_000_000_000 + i * 100_000_000, rng.integers(0, 255, shape, dtype=np.uint8),
                        rng.integers(0, 255, shape, dtype=np.uint8), calib, se3_exp(rng.normal(size=6) * 0.1))
            for i in range(n)]


@pytest.mark.parametrize("color", [False, True])
def test_write_read_round_trip(tmp_path, color):
    frames = _frames(color=color)
    assert write_kitti(frames, tmp_path) == 4
    r = KittiReader(tmp_path, "00", color=color)
    out = list(r)
    assert len(out) == 4 and r.skipped.count == 0
    assert r.calibration.intrinsics == frames[0].calibration.intrinsics
    assert r.calibration.baseline_m == pytest.approx(0.54)
    for a, b in zip(frames, out):
        np.testing.assert_array_equal(a.left, b.left)
        np.testing.assert_array_equal(a.right, b.right)
        np.testing.assert_allclose(a.T_world_cam, b.T_world_cam, atol=1e-7)
        assert a.stamp_ns == b.stamp_ns


def test_real_kitti_calibration_color_cameras(tmp_path):
    write_kitti(_frames(color=False), tmp_path)
    seq = tmp_path / "sequences" / "00"
    (seq / "calib.txt").write_text(KITTI00_CALIB)
    gray = KittiReader(tmp_path)
    assert gray.calibration.baseline_m == pytest.approx(386.1448 / 718.856)
    (seq / "image_2").mkdir()
    (seq / "image_3").mkdir()
    for d0, d2 in (("image_0", "image_2"), ("image_1", "image_3")):
        for f in (seq / d0).iterdir():
            (seq / d2 / f.name).write_bytes(f.read_bytes())
    color = KittiReader(tmp_path, color=True)
    # P = K [I | t]: camera centers at -K^-1 P[:, 3] in the camera-0 frame.
    calib = read_kitti_calib(seq / "calib.txt")
    K = calib["P2"][:, :3]
    c2, c3 = (-np.linalg.solve(K, calib[k][:, 3]) for k in ("P2", "P3"))
    assert color.calibration.baseline_m == pytest.approx(c3[0] - c2[0])
    assert 0.53 < color.calibration.baseline_m < 0.54
    # Ground truth moves to camera 2, which sits 6 cm left of camera 0.
    np.testing.assert_allclose(color.calibration.T_raw_rect[:3, 3], c2)
    assert -0.065 < c2[0] < -0.055
    np.testing.assert_allclose(color.poses[0][:3, 3],
                               gray.poses[0][:3, 3] + gray.poses[0][:3, :3] @ color.calibration.T_raw_rect[:3, 3])


def test_malformed_calibration_line_is_named(tmp_path):
    write_kitti(_frames(), tmp_path)
    calib = tmp_path / "sequences" / "00" / "calib.txt"
    calib.write_text(KITTI00_CALIB.replace("P1: 7.188560000000e+02 0.0", "P1: 7.188560000000e+02 zero"))
    with pytest.raises(DatasetError, match=rf"{calib}:2: not a number"):
        read_kitti_calib(calib)
    calib.write_text("P0: 1 2 3\n")
    with pytest.raises(DatasetError, match=rf"{calib}:1: expected 'KEY: 12 numbers'"):
        KittiReader(tmp_path)


def test_missing_and_truncated_images_are_skipped_and_counted(tmp_path):
    write_kitti(_frames(), tmp_path)
    seq = tmp_path / "sequences" / "00"
    (seq / "image_1" / "000001.png").unlink()
    png = seq / "image_0" / "000002.png"
    png.write_bytes(png.read_bytes()[:-30])
    r = KittiReader(tmp_path)
    out = list(r)
    assert [f.index for f in out] == [0, 3]
    assert r.skipped.count == 2
    assert any("000001.png" in s and "cannot read" in s for s in r.skipped.reasons)
    assert any(str(png) in s and "truncated PNG" in s for s in r.skipped.reasons)


def test_not_a_kitti_folder(tmp_path):
    with pytest.raises(DatasetError, match="not a KITTI odometry folder"):
        KittiReader(tmp_path)
