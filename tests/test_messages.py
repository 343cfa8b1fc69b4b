import struct

import numpy as np
import pytest

from onboard.geometry.se3 import se3_exp
from onboard.io.errors import DatasetError
from onboard.io.images import decode_image, encode_png
from onboard.runtime.messages import (FrameMessage, FrameSizeError, MessageError, PoseMessage, decode_frame,
                                      decode_pose, decode_status, encode_frame, encode_pose, encode_status)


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


def _png_frame(stamp, left: bytes, right: bytes, w=8, h=8, c=1) -> bytes:
    head = struct.pack("<4sBBHqIHHBBxxII", b"LSGF", 1, 1, 0, stamp, 0, w, h, c, 0, len(left), len(right))
    return head + left + right


def test_malformed_png_images_raise_the_documented_error_not_the_decoders():
    img = np.full((8, 8), 7, np.uint8)
    png = encode_png(img)
    forged = png[:16] + struct.pack(">II", 40000, 40000) + png[24:]  # IHDR claims 40000x40000
    for left, match in [(b"", "not a PNG \\(0 bytes\\)"), (forged, "PNG header says 40000x40000, expected 8x8"),
                        (b"\xff\xd8\xff" + bytes(40), "not a PNG"), (png[:8] + bytes(40), "truncated PNG"),
                        (png[:30] + png[-12:], "not a decodable image")]:
        with pytest.raises(MessageError, match=match):
            decode_frame(_png_frame(1, left, png))
    with pytest.raises(FrameSizeError, match="40000x40000x1, the rig is 8x8x1"):
        decode_frame(_png_frame(1, forged, forged, 40000, 40000), expect=(8, 8, 1))
    np.testing.assert_array_equal(decode_frame(_png_frame(1, png, png), expect=(8, 8, 1)).left, img)
    with pytest.raises(DatasetError, match="more than"):
        decode_image(png[:16] + struct.pack(">II", 1 << 20, 1 << 20) + png[24:], 1, "x")
    with pytest.raises(DatasetError, match="empty image"):
        decode_image(b"", 1, "x")
