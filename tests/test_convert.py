import numpy as np

from onboard.io.euroc import EurocReader
from onboard.io.kitti import KittiReader
from onboard.io.mcap_log import McapLogReader
from tools.convert import convert

from .conftest import EUROC_MICRO


def test_mcap_to_kitti_and_back_is_lossless(tmp_path, indoor_log):
    r1 = convert(indoor_log, tmp_path / "kitti", "kitti")
    assert r1["frames"] == 6 and r1["skipped"] == 0
    r2 = convert(tmp_path / "kitti", tmp_path / "back.mcap", "mcap")
    assert r2["frames"] == 6
    a, b = list(McapLogReader(indoor_log)), list(McapLogReader(tmp_path / "back.mcap"))
    k = KittiReader(tmp_path / "kitti")
    assert k.calibration.intrinsics == McapLogReader(indoor_log).calibration.intrinsics
    for fa, fb in zip(a, b):
        assert fa.stamp_ns == fb.stamp_ns
        np.testing.assert_array_equal(fa.left, fb.left)
        np.testing.assert_array_equal(fa.right, fb.right)
        np.testing.assert_allclose(fa.T_world_cam, fb.T_world_cam, atol=1e-7)


def test_euroc_to_mcap_to_euroc(tmp_path):
    convert(EUROC_MICRO, tmp_path / "e.mcap", "mcap")
    log = McapLogReader(tmp_path / "e.mcap")
    src = list(EurocReader(EUROC_MICRO))
    assert len(log) == 3 and log.calibration.baseline_m == src[0].calibration.baseline_m
    convert(tmp_path / "e.mcap", tmp_path / "euroc", "euroc")
    back = list(EurocReader(tmp_path / "euroc"))
    np.testing.assert_array_equal(back[1].right, src[1].right)
    np.testing.assert_allclose(back[1].T_world_cam, src[1].T_world_cam, atol=1e-7)
