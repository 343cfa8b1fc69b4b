import shutil

import cv2
import numpy as np
import pytest

from onboard.geometry.se3 import inverse, rotation_angle_deg
from onboard.io.errors import DatasetError
from onboard.io.euroc import EurocReader, write_euroc
from onboard.io.trajectory_files import read_euroc_groundtruth

from .conftest import EUROC_MICRO


def test_reads_rectified_frames_with_ground_truth():
    r = EurocReader(EUROC_MICRO)
    frames = list(r)
    assert len(frames) == 3 and r.skipped.count == 0
    assert frames[0].left.shape == (480, 752) and frames[0].left.dtype == np.uint8
    assert r.calibration.baseline_m == pytest.approx(0.110, abs=0.002)  # the VI-Sensor's 11 cm
    # The first image stamp is a ground-truth row: the pose there is T_W_B @ T_BS @ T_raw_rect exactly.
    stamps, T_W_B = read_euroc_groundtruth(EUROC_MICRO / "mav0" / "state_groundtruth_estimate0" / "data.csv")
    i = int(np.searchsorted(stamps, frames[0].stamp_ns))
    np.testing.assert_allclose(frames[0].T_world_cam, T_W_B[i] @ r.T_body_rect, atol=1e-9)
    # The drone is nearly static over these frames.
    rel = inverse(frames[0].T_world_cam) @ frames[-1].T_world_cam
    assert np.linalg.norm(rel[:3, 3]) < 0.05 and rotation_angle_deg(rel[:3, :3]) < 2.0


def test_rectification_aligns_rows_on_real_images():
    f = next(iter(EurocReader(EUROC_MICRO)))
    orb = cv2.ORB_create(1000)
    k1, d1 = orb.detectAndCompute(f.left, None)
    k2, d2 = orb.detectAndCompute(f.right, None)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(d1, d2)
    dy = np.array([k1[m.queryIdx].pt[1] - k2[m.trainIdx].pt[1] for m in matches])
    dx = np.array([k1[m.queryIdx].pt[0] - k2[m.trainIdx].pt[0] for m in matches])
    good = np.abs(dy) < 5
    assert good.sum() > 100
    assert np.median(np.abs(dy[good])) < 0.5
    assert np.median(dx[good]) > 0  # positive disparity: the right camera is to the right


def test_unmatched_stamp_and_missing_image_are_counted(tmp_path):
    root = tmp_path / "seq"
    shutil.copytree(EUROC_MICRO, root)
    csv = root / "mav0" / "cam1" / "data.csv"
    lines = csv.read_text().splitlines()
    csv.write_text("\n".join(lines[:-1]) + "\n")  # the last right image is unlisted
    first_left = lines[1].split(",")[1]
    (root / "mav0" / "cam0" / "data" / first_left).unlink()
    r = EurocReader(root)
    frames = list(r)
    assert len(frames) == 1 and r.skipped.count == 2
    assert any("cam0/data.csv:4" in s and "no stereo partner" in s for s in r.skipped.reasons)


def test_malformed_sensor_yaml(tmp_path):
    root = tmp_path / "seq"
    shutil.copytree(EUROC_MICRO, root)
    y = root / "mav0" / "cam1" / "sensor.yaml"
    y.write_text(y.read_text().replace("intrinsics:", "intrinsix:"))
    with pytest.raises(DatasetError, match=rf"{y}: malformed sensor.yaml"):
        EurocReader(root)


def test_write_read_round_trip(tmp_path):
    src = list(EurocReader(EUROC_MICRO))
    assert write_euroc(src, tmp_path / "out") == 3
    r = EurocReader(tmp_path / "out")
    back = list(r)
    assert r.calibration.intrinsics == src[0].calibration.intrinsics
    assert r.calibration.baseline_m == pytest.approx(src[0].calibration.baseline_m)
    for a, b in zip(src, back):
        np.testing.assert_array_equal(a.left, b.left)
        np.testing.assert_allclose(a.T_world_cam, b.T_world_cam, atol=1e-7)
