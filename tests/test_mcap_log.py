import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap_protobuf.writer import Writer

from onboard.geometry.camera import PinholeIntrinsics, StereoCalibration
from onboard.geometry.se3 import se3_exp
from onboard.io.errors import DatasetError
from onboard.io.frames import StereoFrame
from onboard.io.mcap_log import (LEFT_IMAGE, McapLogReader, McapLogWriter, _calibration_message, read_ground_truth,
                                 LEFT_CALIB, RIGHT_CALIB, RIGHT_IMAGE)
from onboard.io.images import encode_png

CALIB = StereoCalibration(PinholeIntrinsics(60.0, 61.0, 31.5, 23.5, 64, 48), 0.11)


def _frames(n=3, color=True, depth=True):
    rng = np.random.default_rng(0)
    shape = (48, 64, 3) if color else (48, 64)
    return [StereoFrame(i, 1_700_000_000_000_000_000 + i * 50_000_000, rng.integers(0, 255, shape, dtype=np.uint8),
                        rng.integers(0, 255, shape, dtype=np.uint8), CALIB, se3_exp(rng.normal(size=6)),
                        rng.uniform(0, 30, (48, 64)).astype(np.float32) if depth else None) for i in range(n)]


@pytest.mark.parametrize("image_format, color", [("png", True), ("raw", True), ("png", False), ("raw", False)])
def test_round_trip(tmp_path, image_format, color):
    frames = _frames(color=color)
    with McapLogWriter(tmp_path / "a.mcap", image_format=image_format) as log:
        for f in frames:
            log.write(f)
    r = McapLogReader(tmp_path / "a.mcap")
    assert len(r) == 3 and r.channels == (3 if color else 1)
    assert r.calibration.intrinsics == CALIB.intrinsics and r.calibration.baseline_m == pytest.approx(0.11)
    out = list(r)
    assert r.skipped.count == 0 and len(out) == 3
    for a, b in zip(frames, out):
        assert a.stamp_ns == b.stamp_ns
        np.testing.assert_array_equal(a.left, b.left)
        np.testing.assert_array_equal(a.right, b.right)
        np.testing.assert_allclose(a.depth, b.depth, atol=0.0005)  # millimeters
        np.testing.assert_allclose(a.T_world_cam, b.T_world_cam, atol=1e-12)
    stamps, poses = read_ground_truth(tmp_path / "a.mcap")
    np.testing.assert_array_equal(stamps, [f.stamp_ns for f in frames])


def test_truncated_log_is_rejected_naming_the_file(tmp_path):
    with McapLogWriter(tmp_path / "a.mcap") as log:
        for f in _frames():
            log.write(f)
    data = (tmp_path / "a.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match=rf"{tmp_path / 'cut.mcap'}: truncated MCAP"):
        McapLogReader(tmp_path / "cut.mcap")
    (tmp_path / "junk.mcap").write_bytes(b"hello world, not a log")
    with pytest.raises(DatasetError, match="not an MCAP file"):
        McapLogReader(tmp_path / "junk.mcap")


def test_interrupted_recording_leaves_no_log(tmp_path):
    with pytest.raises(RuntimeError):
        with McapLogWriter(tmp_path / "a.mcap") as log:
            log.write(_frames(1)[0])
            raise RuntimeError("camera unplugged")
    assert not (tmp_path / "a.mcap").exists() and not list(tmp_path.iterdir())


def test_corrupt_image_and_missing_partner_are_skipped_and_counted(tmp_path):
    """A log written by another tool: frame 1 has a corrupt PNG, frame 2 lacks its right image."""
    path = tmp_path / "other.mcap"
    frames = _frames(4, color=False, depth=False)
    with open(path, "wb") as fh:
        w = Writer(fh)
        s0 = frames[0].stamp_ns
        w.write_message(LEFT_CALIB, _calibration_message(CALIB, False, s0), s0, s0)
        w.write_message(RIGHT_CALIB, _calibration_message(CALIB, True, s0), s0, s0)
        for f in frames:
            left = encode_png(f.left)
            if f.index == 1:
                left = left[:40] + b"\x00" * 20 + left[60:]
            w.write_message(LEFT_IMAGE, CompressedImage(format="png", data=left), f.stamp_ns, f.stamp_ns)
            if f.index != 2:
                w.write_message(RIGHT_IMAGE, CompressedImage(format="png", data=encode_png(f.right)), f.stamp_ns,
                                f.stamp_ns)
        w.finish()
    r = McapLogReader(path)
    out = list(r)
    assert [f.index for f in out] == [0, 3]
    assert r.skipped.count == 2
    assert any("right image missing" in s for s in r.skipped.reasons)
    assert all(str(path) in s for s in r.skipped.reasons)
