"""MCAP flight logs with Foxglove protobuf schemas, the project's recording format.

Channels (all ``log_time`` = the frame's ``stamp_ns``):

| topic | schema | content |
|---|---|---|
| ``/camera/left/image``, ``/camera/right/image`` | foxglove.CompressedImage (png) or foxglove.RawImage (mono8 / rgb8) | rectified images |
| ``/camera/left/calibration``, ``/camera/right/calibration`` | foxglove.CameraCalibration | rectified intrinsics; the right P carries Tx = -fx * baseline |
| ``/ground_truth/pose`` | foxglove.PoseInFrame (frame ``world``) | T_world_cam of the left camera |
| ``/ground_truth/depth`` | foxglove.RawImage (16UC1) | z-depth of the left image in millimeters (the ROS / Foxglove depth convention), 0 = invalid or beyond 65.5 m |

Foxglove opens such a file as it is. Writers write to ``<name>.partial`` and rename on close, so
an interrupted recording never leaves a file that looks complete; readers reject a file that lacks
the MCAP footer (truncated) with an error naming it.
"""
from __future__ import annotations

import os
import struct
from pathlib import Path
from typing import Iterator, Optional

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap_protobuf.writer import Writer
from zstandard import ZstdError

from ..errors import InputError
from ..geometry.camera import PinholeIntrinsics, StereoCalibration
from ..geometry.se3 import make_pose, quat_to_rot, rot_to_quat
from .errors import DatasetError, log
from .frames import StereoFrame, StereoSequence
from .images import decode_image, encode_png, image_channels
from .trajectory_files import MAX_STAMP_NS

LEFT_IMAGE, RIGHT_IMAGE = "/camera/left/image", "/camera/right/image"
LEFT_CALIB, RIGHT_CALIB = "/camera/left/calibration", "/camera/right/calibration"
GT_POSE, GT_DEPTH = "/ground_truth/pose", "/ground_truth/depth"
FORMAT_NAME, FORMAT_VERSION = "lsg-slam.stereo-log", "1"
_MAGIC = b"\x89MCAP0\r\n"
MAX_DEPTH_MM = 65535
_SCHEMAS = {cls.DESCRIPTOR.full_name: cls for cls in (CameraCalibration, CompressedImage, PoseInFrame, RawImage)}


def _stamp(msg, ns: int) -> None:
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(int(ns), 1_000_000_000)


def _image_message(img: np.ndarray, stamp_ns: int, frame_id: str, image_format: str):
    if image_format == "png":
        msg = CompressedImage(frame_id=frame_id, format="png", data=encode_png(img))
    else:
        rgb = img.ndim == 3
        msg = RawImage(frame_id=frame_id, width=img.shape[1], height=img.shape[0],
                       encoding="rgb8" if rgb else "mono8", step=img.shape[1] * (3 if rgb else 1),
                       data=np.ascontiguousarray(img).tobytes())
    _stamp(msg, stamp_ns)
    return msg


def _calibration_message(calib: StereoCalibration, right: bool, stamp_ns: int) -> CameraCalibration:
    intr = calib.intrinsics
    K = intr.K
    P = np.hstack([K, np.zeros((3, 1))])
    if right:
        P[0, 3] = -intr.fx * calib.baseline_m
    msg = CameraCalibration(frame_id="camera_right" if right else "camera_left", width=intr.width,
                            height=intr.height, distortion_model="plumb_bob", D=[0.0] * 5,
                            K=K.ravel().tolist(), R=np.eye(3).ravel().tolist(), P=P.ravel().tolist())
    _stamp(msg, stamp_ns)
    return msg


class McapLogWriter:
    """Writes stereo frames (and their ground truth, when present) to an MCAP log.

    ``image_format``: ``png`` (lossless, compact) or ``raw`` (fast, zstd-chunked). Use as a
    context manager; the file appears under its name only when closed without error.
    """

    def __init__(self, path: str | Path, image_format: str = "png", metadata: Optional[dict[str, str]] = None):
        if image_format not in ("png", "raw"):
            raise InputError(f"image_format must be 'png' or 'raw', got {image_format!r}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._partial = self.path.with_name(self.path.name + ".partial")
        self._file = open(self._partial, "wb")
        self._writer = Writer(self._file)
        self._metadata = {"version": FORMAT_VERSION, **(metadata or {})}
        self.image_format = image_format
        self._calib: Optional[StereoCalibration] = None
        self.frames = 0

    def write(self, frame: StereoFrame) -> None:
        """Append one frame; every frame must share the first frame's calibration and image size."""
        s = frame.stamp_ns
        if self._calib is None:
            self._calib = frame.calibration
            self._channels = 3 if frame.left.ndim == 3 else 1
            self._writer.write_message(LEFT_CALIB, _calibration_message(frame.calibration, False, s), s, s)
            self._writer.write_message(RIGHT_CALIB, _calibration_message(frame.calibration, True, s), s, s)
        elif frame.calibration.intrinsics != self._calib.intrinsics:
            raise ValueError("all frames of a log must share one calibration")
        self._writer.write_message(LEFT_IMAGE, _image_message(frame.left, s, "camera_left", self.image_format), s, s)
        self._writer.write_message(RIGHT_IMAGE, _image_message(frame.right, s, "camera_right", self.image_format), s, s)
        if frame.T_world_cam is not None:
            T = frame.T_world_cam
            msg = PoseInFrame(frame_id="world")
            _stamp(msg, s)
            msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in T[:3, 3])
            w, x, y, z = rot_to_quat(T[:3, :3])
            msg.pose.orientation.w, msg.pose.orientation.x = w, x
            msg.pose.orientation.y, msg.pose.orientation.z = y, z
            self._writer.write_message(GT_POSE, msg, s, s)
        if frame.depth is not None:
            mm = np.round(np.asarray(frame.depth, dtype=np.float64) * 1000.0)
            d = np.where((mm > 0) & (mm <= MAX_DEPTH_MM), mm, 0).astype("<u2")
            msg = RawImage(frame_id="camera_left", width=d.shape[1], height=d.shape[0], encoding="16UC1",
                           step=d.shape[1] * 2, data=d.tobytes())
            _stamp(msg, s)
            self._writer.write_message(GT_DEPTH, msg, s, s)
        self.frames += 1

    def close(self) -> None:
        """Finish the file (index, footer) and move it to its final name."""
        if self._file.closed:
            return
        channels = "0" if self._calib is None else str(self._channels)
        self._writer.add_metadata(FORMAT_NAME, {**self._metadata, "channels": channels, "frames": str(self.frames)})
        self._writer.finish()
        self._file.close()
        os.replace(self._partial, self.path)

    def abort(self) -> None:
        """Drop an unfinished recording (the .partial file is removed)."""
        if not self._file.closed:
            self._file.close()
        self._partial.unlink(missing_ok=True)

    def __enter__(self) -> "McapLogWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def _check_complete(path: Path) -> None:
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(8)
            f.seek(max(size - 8, 0))
            tail = f.read(8)
    except OSError as e:
        raise DatasetError(path, f"cannot read: {e.strerror}") from None
    if head != _MAGIC:
        raise DatasetError(path, "not an MCAP file (bad magic)")
    if tail != _MAGIC:
        raise DatasetError(path, "truncated MCAP file (no footer): the recording was interrupted")


# what a corrupt MCAP file makes the mcap package raise: its own errors, protobuf's, a bad zstd / lz4 chunk (ZstdError,
# RuntimeError), short records (struct.error, EOFError), absurd lengths or times (OverflowError, ValueError, KeyError)
CORRUPT = (McapError, DecodeError, OSError, ValueError, EOFError, KeyError, struct.error, OverflowError, RuntimeError,
           ZstdError, MemoryError)  # MemoryError: a forged record length the reader tries to allocate


def _decode_image(msg, channels: int, what: str) -> np.ndarray:
    if isinstance(msg, CompressedImage):
        return decode_image(msg.data, channels, what)
    if not isinstance(msg, RawImage):
        raise DatasetError(what, f"an image channel holds a {type(msg).__name__}")
    n = 3 if msg.encoding == "rgb8" else 1
    if msg.encoding not in ("rgb8", "mono8") or len(msg.data) != msg.width * msg.height * n:
        raise DatasetError(what, f"raw image {msg.width}x{msg.height} {msg.encoding!r} with {len(msg.data)} bytes")
    img = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.width, n)
    return img[:, :, 0].copy() if n == 1 else img.copy()


class McapLogReader(StereoSequence):
    """Stereo frames of an MCAP log written by :class:`McapLogWriter` (or any log with those topics)."""

    def __init__(self, path: str | Path):
        super().__init__()
        self.path = Path(path)
        _check_complete(self.path)
        try:
            with open(self.path, "rb") as f:
                reader = make_reader(f)
                summary = reader.get_summary()
                if summary is None:
                    raise DatasetError(self.path, "MCAP file has no summary section")
                topics = {c.topic: c for c in summary.channels.values()}
                for needed in (LEFT_IMAGE, RIGHT_IMAGE, LEFT_CALIB, RIGHT_CALIB):
                    if needed not in topics:
                        raise DatasetError(self.path, f"no {needed} channel: not a stereo log")
                counts = summary.statistics.channel_message_counts if summary.statistics else {}
                self._n = int(counts.get(topics[LEFT_IMAGE].id, 0))
                calib = {}
                for _, channel, message in reader.iter_messages(topics=[LEFT_CALIB, RIGHT_CALIB]):
                    calib.setdefault(channel.topic, CameraCalibration.FromString(message.data))
                    if len(calib) == 2:
                        break
                self.metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        except CORRUPT as e:
            if isinstance(e, DatasetError):
                raise
            raise DatasetError(self.path, f"unreadable MCAP: {type(e).__name__}: {str(e)[:120]}") from None
        if len(calib) < 2:
            raise DatasetError(self.path, "a calibration channel holds no message")
        left, right = calib[LEFT_CALIB], calib[RIGHT_CALIB]
        K, P_r = np.array(left.K, np.float64), np.array(right.P, np.float64)
        if K.shape != (9,) or P_r.shape != (12,):
            raise DatasetError(self.path, "calibration: K must hold 9 numbers and P 12")
        K, P_r = K.reshape(3, 3), P_r.reshape(3, 4)
        if not (np.isfinite(K).all() and np.isfinite(P_r).all() and K[0, 0] > 0 and K[1, 1] > 0 and P_r[0, 0] > 0
                and P_r[0, 3] < 0 and 0 < left.width <= 16384 and 0 < left.height <= 16384):
            raise DatasetError(self.path, "calibration: finite positive focal lengths and image size, and the right "
                                          "camera's P must carry Tx = -fx * baseline < 0")
        self.calibration = StereoCalibration(PinholeIntrinsics.from_K(K, left.width, left.height),
                                             float(-P_r[0, 3] / P_r[0, 0]))
        ours = self.metadata.get(FORMAT_NAME, {})
        self.channels = int(ours["channels"]) if ours.get("channels") in ("1", "3") else self._first_image_channels()

    def _first_image_channels(self) -> int:
        """Channels of the first left image, for logs written by other tools (1 when unknown)."""
        try:
            with open(self.path, "rb") as f:
                for schema, _, message in make_reader(f).iter_messages(topics=[LEFT_IMAGE]):
                    cls = _SCHEMAS.get(schema.name) if schema is not None else None
                    if cls is RawImage:
                        return 3 if RawImage.FromString(message.data).encoding == "rgb8" else 1
                    if cls is CompressedImage:
                        return image_channels(CompressedImage.FromString(message.data).data)
                    break
        except CORRUPT as e:
            raise DatasetError(self.path, f"unreadable MCAP: {type(e).__name__}: {str(e)[:120]}") from None
        return 1

    def __len__(self) -> int:
        return self._n

    def __iter__(self) -> Iterator[StereoFrame]:
        topics = [LEFT_IMAGE, RIGHT_IMAGE, GT_POSE, GT_DEPTH]
        pending: dict[str, object] = {}
        stamp: Optional[int] = None
        index = 0
        with open(self.path, "rb") as f:
            try:
                for schema, channel, message in make_reader(f).iter_messages(topics=topics, log_time_order=True):
                    if stamp is not None and message.log_time != stamp:
                        frame = self._assemble(index, stamp, pending)
                        if frame is not None:
                            yield frame
                        index += 1
                        pending = {}
                    stamp = message.log_time
                    cls = _SCHEMAS.get(schema.name) if schema is not None else None
                    if cls is None:
                        self.skipped.add(f"{self.path}: {channel.topic} has schema "
                                         f"{getattr(schema, 'name', None)!r}, not a Foxglove image/pose")
                        continue
                    try:
                        pending[channel.topic] = cls.FromString(message.data)
                    except DecodeError:
                        pending[channel.topic] = DatasetError(self.path, f"{channel.topic} at {stamp}: bad protobuf")
            except CORRUPT as e:
                raise DatasetError(self.path, f"corrupt MCAP after {index} frames: {type(e).__name__}: "
                                              f"{str(e)[:120]}") from None
        if stamp is not None:
            frame = self._assemble(index, stamp, pending)
            if frame is not None:
                yield frame

    def _assemble(self, index: int, stamp: int, msgs: dict[str, object]) -> Optional[StereoFrame]:
        where = f"{self.path}: frame at {stamp} ns"
        if stamp > MAX_STAMP_NS:
            self.skipped.add(f"{where}: time out of range")
            return None
        if LEFT_IMAGE not in msgs or RIGHT_IMAGE not in msgs:
            self.skipped.add(f"{where}: {'left' if LEFT_IMAGE not in msgs else 'right'} image missing")
            return None
        try:
            for m in msgs.values():
                if isinstance(m, DatasetError):
                    raise m
            left = _decode_image(msgs[LEFT_IMAGE], self.channels, f"{where} left")
            right = _decode_image(msgs[RIGHT_IMAGE], self.channels, f"{where} right")
        except DatasetError as e:
            self.skipped.add(str(e))
            return None
        size = (self.calibration.intrinsics.height, self.calibration.intrinsics.width)
        if left.shape[:2] != size or right.shape[:2] != size:
            self.skipped.add(f"{where}: image size {left.shape[:2]}/{right.shape[:2]}, calibration says {size}")
            return None
        T = None
        if GT_POSE in msgs and not isinstance(msgs[GT_POSE], PoseInFrame):
            self.skipped.add(f"{where}: {GT_POSE} holds a {type(msgs[GT_POSE]).__name__}")
            return None
        if GT_POSE in msgs:
            T = _pose_of(msgs[GT_POSE].pose)
            if T is None:
                self.skipped.add(f"{where}: ground-truth pose is not finite or its quaternion is zero")
                return None
        depth = None
        if GT_DEPTH in msgs and isinstance(msgs[GT_DEPTH], RawImage):
            d = msgs[GT_DEPTH]
            if d.encoding == "16UC1" and len(d.data) == d.width * d.height * 2:
                depth = np.frombuffer(d.data, "<u2").reshape(d.height, d.width).astype(np.float32) / 1000.0
            elif d.encoding == "32FC1" and len(d.data) == d.width * d.height * 4:
                depth = np.frombuffer(d.data, "<f4").reshape(d.height, d.width).copy()
            else:
                log.warning("%s: ground-truth depth %dx%d %r with %d bytes ignored", where, d.width, d.height,
                            d.encoding, len(d.data))
        return StereoFrame(index, stamp, left, right, self.calibration, T, depth)


def _pose_of(p) -> Optional[np.ndarray]:
    """A protobuf Pose as T (4, 4); None when not finite or its quaternion is zero."""
    q = np.array([p.orientation.w, p.orientation.x, p.orientation.y, p.orientation.z])
    t = np.array([p.position.x, p.position.y, p.position.z])
    if not (np.isfinite(q).all() and np.isfinite(t).all()) or np.linalg.norm(q) < 1e-6:
        return None
    return make_pose(quat_to_rot(q), t)


def read_poses(path: str | Path, topic: str = GT_POSE) -> tuple[np.ndarray, np.ndarray]:
    """The PoseInFrame messages of ``topic`` in an MCAP file (a log's ground truth by default; a flight log's
    ``/slam/pose``), without decoding images: (stamps_ns (N,), T_world_cam (N, 4, 4)) in log-time order."""
    path = Path(path)
    _check_complete(path)
    stamps, poses = [], []
    try:
        with open(path, "rb") as f:
            for _, _, message in make_reader(f).iter_messages(topics=[topic], log_time_order=True):
                T = _pose_of(PoseInFrame.FromString(message.data).pose)
                if T is None or message.log_time > MAX_STAMP_NS:
                    raise DatasetError(path, f"{topic} at {message.log_time}: not finite, a zero quaternion or "
                                             f"a time out of range")
                stamps.append(message.log_time)
                poses.append(T)
    except CORRUPT as e:
        if isinstance(e, DatasetError):
            raise
        raise DatasetError(path, f"unreadable MCAP: {type(e).__name__}: {str(e)[:120]}") from None
    if not stamps:
        what = ": the log has no ground truth" if topic == GT_POSE else ""
        raise DatasetError(path, f"no {topic} messages{what}")
    return np.array(stamps, dtype=np.int64), np.array(poses)


def read_ground_truth(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth poses of a log without decoding images: (stamps_ns (N,), T_world_cam (N, 4, 4))."""
    return read_poses(path, GT_POSE)
