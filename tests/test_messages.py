import numpy as np
import pytest

from onboard.geometry.se3 import se3_exp
from onboard.runtime.messages import (FrameMessage, MessageError, PoseMessage, decode_frame, decode_pose,
                                      decode_status, encode_frame, encode_pose, encode_status)


@pytest.mark.parametrize("encoding, shape", [("raw", (48, 64)), ("png", (48, 64)), ("raw", (48, 64, 3)),
                                             ("png", (48, 64, 3))])
def test_frame_round_trip(encoding, shape):
    rng = np.random.default_rng(0)
    m = FrameMessage(1_700_000_000_123_456_789, rng.integers(0, 255, shape, dtype=np.uint8),
                     rng.integers(0, 255, shape, dtype=np.uint8), 7)
    out = decode_frame(encode_frame(m, encoding))
    assert out.stamp_ns == m.stamp_ns and out.calibration_id == 7
    np.testing.assert_array_equal(out.left, m.left)
    np.testing.assert_array_equal(out.right, m.right)


def test_malformed_frames_are_rejected():
    img = np.zeros((8, 8), np.uint8)
    data = encode_frame(FrameMessage(1, img, img))
    with pytest.raises(MessageError, match="shorter than"):
        decode_frame(data[:10])
    with pytest.raises(MessageError, match="header says"):
        decode_frame(data[:-3])
    with pytest.raises(MessageError, match="bad magic"):
        decode_frame(b"XXXX" + data[4:])
    with pytest.raises(MessageError, match="wire version 9"):
        decode_frame(data[:4] + bytes([9]) + data[5:])
    png = encode_frame(FrameMessage(1, img, img), "png")
    with pytest.raises(MessageError):
        decode_frame(png[:-20] + b"\x00" * 20)


def test_pose_and_status_round_trip():
    T = se3_exp([1.0, 2.0, 3.0, 0.1, -0.2, 0.3])
    p = decode_pose(encode_pose(PoseMessage(42, T, 0.8, 3, "recovering")))
    np.testing.assert_allclose(p.T_world_cam, T)
    assert (p.stamp_ns, p.reset_counter, p.state) == (42, 3, "recovering") and p.quality == pytest.approx(0.8)
    with pytest.raises(MessageError, match="expected"):
        decode_pose(encode_pose(PoseMessage(42, T, 0.8, 3)) + b"x")
    assert decode_status(encode_status({"frames": 5}))["frames"] == 5
    with pytest.raises(MessageError, match="version"):
        decode_status(b'{"frames": 5}')
