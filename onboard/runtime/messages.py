"""Versioned wire format of the messages on Zenoh (little-endian, version 1).

Stereo frame, key ``<prefix>/camera/stereo``::

    header  "<4sBBHqIHHBBxx II"  = magic b"LSGF", version 1, encoding (0 raw, 1 png), reserved u16,
            stamp_ns i64, calibration_id u32, width u16, height u16, channels u8 (1 or 3),
            pad, left_len u32, right_len u32
    payload left bytes, then right bytes (raw: H*W*C uint8 row-major; png: PNG files)

Pose, key ``<prefix>/slam/pose``::

    "<4sBBHq12dfIb3x" = magic b"LSGP", version 1, tracking state (0 lost, 1 ok, 2 recovering),
            reserved u16, stamp_ns i64, T_world_cam rows 0-2 (12 float64, row-major), quality f32
            (0..1), reset_counter u32, reserved

Status, key ``<prefix>/slam/status``: UTF-8 JSON object with ``"version": 1``.

Decoding raises :class:`MessageError` on a wrong magic, version, size or content (the image decoders'
own errors included), and :class:`FrameSizeError` (a MessageError) for a frame of another size than
the receiver's rig, found in the header before any image is decoded; receivers count those and go on.
"""
from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..errors import InputError
from ..io.errors import DatasetError
from ..io.images import PNG_SIGNATURE, decode_image, encode_png

VERSION = 1
_FRAME = struct.Struct("<4sBBHqIHHBBxxII")
_POSE = struct.Struct("<4sBBHq12dfIb3x")
ENCODINGS = {"raw": 0, "png": 1}
TRACKING_STATES = {0: "lost", 1: "ok", 2: "recovering"}


class MessageError(InputError):
    """A message that cannot be decoded (wrong magic, version, size or content)."""


class FrameSizeError(MessageError):
    """A well-formed stereo frame of another image size or channel count than expected."""


@dataclass
class FrameMessage:
    stamp_ns: int
    left: np.ndarray
    right: np.ndarray
    calibration_id: int = 0


@dataclass
class PoseMessage:
    stamp_ns: int
    T_world_cam: np.ndarray
    quality: float
    reset_counter: int
    state: str = "ok"


def encode_frame(msg: FrameMessage, encoding: str = "raw") -> bytes:
    """Stereo pair (uint8 HxW or HxWx3, same shape) -> bytes."""
    if msg.left.shape != msg.right.shape or msg.left.dtype != np.uint8 or msg.left.ndim not in (2, 3):
        raise ValueError("left and right must be uint8 images of the same shape")
    h, w = msg.left.shape[:2]
    c = 1 if msg.left.ndim == 2 else msg.left.shape[2]
    if encoding == "png":
        left, right = encode_png(msg.left), encode_png(msg.right)
    else:
        left, right = np.ascontiguousarray(msg.left).tobytes(), np.ascontiguousarray(msg.right).tobytes()
    head = _FRAME.pack(b"LSGF", VERSION, ENCODINGS[encoding], 0, int(msg.stamp_ns), msg.calibration_id, w, h, c, 0,
                       len(left), len(right))
    return head + left + right


def _check_header(data: bytes, size: int, magic: bytes, what: str) -> None:
    if len(data) < size:
        raise MessageError(f"{what}: {len(data)} bytes, shorter than its {size}-byte header")
    if data[:4] != magic:
        raise MessageError(f"{what}: bad magic {data[:4]!r}")
    if data[4] != VERSION:
        raise MessageError(f"{what}: wire version {data[4]}, this build reads version {VERSION}")


def decode_frame(data: bytes, expect: Optional[tuple[int, int, int]] = None) -> FrameMessage:
    """Bytes -> :class:`FrameMessage`. expect: (width, height, channels) of the receiver's rig; a frame of another
    size raises :class:`FrameSizeError` before its images are decoded (a forged size costs nothing)."""
    _check_header(data, _FRAME.size, b"LSGF", "stereo frame")
    _, _, enc, _, stamp, calib_id, w, h, c, _, nl, nr = _FRAME.unpack_from(data)
    if enc not in ENCODINGS.values() or c not in (1, 3) or w == 0 or h == 0:
        raise MessageError(f"stereo frame: bad header (encoding {enc}, {w}x{h}x{c})")
    if len(data) != _FRAME.size + nl + nr:
        raise MessageError(f"stereo frame: {len(data)} bytes, header says {_FRAME.size + nl + nr}")
    if expect is not None and (w, h, c) != tuple(expect):
        raise FrameSizeError(f"frame {stamp}: {w}x{h}x{c}, the rig is {expect[0]}x{expect[1]}x{expect[2]}")
    shape = (h, w) if c == 1 else (h, w, c)
    if enc == 0:
        if nl != h * w * c or nr != h * w * c:
            raise MessageError(f"stereo frame: raw images of {nl}/{nr} bytes for {w}x{h}x{c}")
        # read in place (no copy of the payload's bytes): the images are read-only views of ``data``
        imgs = [np.frombuffer(data, np.uint8, count=n, offset=o).reshape(shape)
                for o, n in ((_FRAME.size, nl), (_FRAME.size + nl, nr))]
    else:
        parts = (("left", data[_FRAME.size:_FRAME.size + nl]), ("right", data[_FRAME.size + nl:]))
        for side, b in parts:
            if b[:8] != PNG_SIGNATURE:
                raise MessageError(f"stereo frame {stamp}: the {side} image is not a PNG ({len(b)} bytes)")
        try:
            imgs = [decode_image(b, c, f"stereo frame {stamp} {side} image", size=(w, h))
                    for side, b in parts]
        except DatasetError as e:
            raise MessageError(str(e)) from None
        if any(i.shape != shape for i in imgs):  # a gray PNG decoded as color, or the reverse
            raise MessageError(f"stereo frame: decoded images {[i.shape for i in imgs]}, header says {shape}")
    return FrameMessage(int(stamp), imgs[0], imgs[1], int(calib_id))


def encode_pose(msg: PoseMessage) -> bytes:
    state = {v: k for k, v in TRACKING_STATES.items()}[msg.state]
    return _POSE.pack(b"LSGP", VERSION, state, 0, int(msg.stamp_ns), *np.asarray(msg.T_world_cam)[:3, :].ravel(),
                      float(msg.quality), int(msg.reset_counter), 0)


def decode_pose(data: bytes) -> PoseMessage:
    _check_header(data, _POSE.size, b"LSGP", "pose")
    if len(data) != _POSE.size:
        raise MessageError(f"pose: {len(data)} bytes, expected {_POSE.size}")
    vals = _POSE.unpack(data)
    state, stamp, rows, quality, reset = vals[2], vals[4], vals[5:17], vals[17], vals[18]
    T = np.eye(4)
    T[:3, :] = np.array(rows).reshape(3, 4)
    if state not in TRACKING_STATES or not np.all(np.isfinite(T)):
        raise MessageError(f"pose: bad state {state} or non-finite pose")
    return PoseMessage(int(stamp), T, float(quality), int(reset), TRACKING_STATES[state])


def encode_status(status: dict) -> bytes:
    return json.dumps({"version": VERSION, **status}, separators=(",", ":")).encode()


def decode_status(data: bytes) -> dict:
    try:
        obj = json.loads(data.decode())
    except (ValueError, RecursionError) as e:  # not UTF-8, not JSON, 5000-digit integers, nested too deep
        raise MessageError(f"status: not JSON: {type(e).__name__}: {str(e)[:80]}") from None
    if not isinstance(obj, dict) or obj.get("version") != VERSION:
        raise MessageError(f"status: expected a JSON object with version {VERSION}")
    return obj
