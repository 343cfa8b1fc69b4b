"""A live view in Foxglove (``viewer.foxglove: true``): a Foxglove WebSocket server (foxglove-sdk) on
``viewer.host:viewer.port``, open it with Foxglove's "Open connection" -> ``ws://HOST:PORT``.

Topics: ``/camera/left`` (the left image, JPEG, decimated to ``viewer.image_hz`` and scaled by
``viewer.image_scale``), ``/slam/pose`` (the camera's pose, foxglove.PoseInFrame in ``world``), ``/slam/trajectory``
(the last ``viewer.trajectory_poses`` poses, foxglove.PosesInFrame), ``/slam/status`` (the status JSON) and
``/map/points`` (the Gaussians' centers and colors of the latest closed submap, foxglove.PointCloud, from the
flight folder).

Off the frame path: the estimator thread only hands over its newest frame and pose (:meth:`LiveView.offer`, a
reference swap under a lock); one thread at nice +10 encodes and sends at most ``viewer.hz`` times a second.
"""

from __future__ import annotations

import collections
import logging
import os
import threading
import time
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from ..config import ViewerConfig
from ..geometry.se3 import rot_to_quat
from ..config import ConfigError

log = logging.getLogger(__name__)


class LiveView:
    """The Foxglove server and its publishing thread; see the module docstring."""

    def __init__(self, cfg: ViewerConfig, flight_dir: Optional[str | Path] = None) -> None:
        import foxglove
        from foxglove.channels import CompressedImageChannel, PointCloudChannel, PoseInFrameChannel, \
            PosesInFrameChannel

        self.cfg = cfg
        self.flight_dir = None if flight_dir is None else Path(flight_dir)
        try:
            self.server = foxglove.start_server(name="lsg onboard", host=cfg.host, port=cfg.port)
        except Exception as e:  # the port taken, a bad host
            raise ConfigError(f"cannot start the Foxglove server on {cfg.host}:{cfg.port}: {e}") from None
        self.port = self.server.port
        self._image = CompressedImageChannel("/camera/left")
        self._pose = PoseInFrameChannel("/slam/pose")
        self._trajectory = PosesInFrameChannel("/slam/trajectory")
        self._points = PointCloudChannel("/map/points")
        self._status = foxglove.Channel("/slam/status", message_encoding="json")
        self._lock = threading.Lock()
        self._latest: Optional[tuple[int, np.ndarray, np.ndarray]] = None  # (stamp_ns, left image, T_world_cam)
        self._status_latest: Optional[dict] = None
        self._poses: collections.deque = collections.deque(maxlen=cfg.trajectory_poses)
        self._last_image = 0.0
        self._submap_mtime = None
        self.sent = collections.Counter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="live-view", daemon=True)
        self._thread.start()

    # -- the frame path's side: never waits -------------------------------------------------------
    def offer(self, stamp_ns: int, left: np.ndarray, T_world_cam: np.ndarray) -> None:
        """The newest frame and its pose (kept by reference; the older one not yet sent is replaced)."""
        with self._lock:
            self._latest = (stamp_ns, left, T_world_cam)

    def offer_status(self, status: dict) -> None:
        with self._lock:
            self._status_latest = status

    # -- the view thread ---------------------------------------------------------------------------
    def _run(self) -> None:
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)
        except (OSError, AttributeError):
            pass
        period = 1.0 / self.cfg.hz
        while not self._stop.wait(period):
            with self._lock:
                latest, self._latest = self._latest, None
                status, self._status_latest = self._status_latest, None
            try:
                if latest is not None:
                    self._send_pose(*latest)
                if status is not None:
                    self._status.log(status)
                    self.sent["status"] += 1
                self._send_points()
            except Exception as e:  # the view never takes the process down
                log.warning("live view: %s", e)

    def _send_pose(self, stamp_ns: int, left: np.ndarray, T_world_cam: np.ndarray) -> None:
        from foxglove.messages import CompressedImage, Pose, PoseInFrame, PosesInFrame, Quaternion, Timestamp, \
            Vector3

        stamp = Timestamp(int(stamp_ns // 1_000_000_000), int(stamp_ns % 1_000_000_000))
        q = rot_to_quat(T_world_cam[:3, :3])  # w x y z
        pose = Pose(position=Vector3(x=float(T_world_cam[0, 3]), y=float(T_world_cam[1, 3]), z=float(T_world_cam[2, 3])),
                    orientation=Quaternion(x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0])))
        self._poses.append(pose)
        self._pose.log(PoseInFrame(timestamp=stamp, frame_id="world", pose=pose))
        self._trajectory.log(PosesInFrame(timestamp=stamp, frame_id="world", poses=list(self._poses)))
        self.sent["pose"] += 1
        now = time.monotonic()
        if now - self._last_image >= 1.0 / self.cfg.image_hz and self._image.has_sinks():
            self._last_image = now
            small = cv2.resize(left, None, fx=self.cfg.image_scale, fy=self.cfg.image_scale,
                               interpolation=cv2.INTER_AREA)
            bgr = cv2.cvtColor(small, cv2.COLOR_RGB2BGR) if small.ndim == 3 else small
            ok, jpeg = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 70])
            if ok:
                self._image.log(CompressedImage(timestamp=stamp, frame_id="camera", data=jpeg.tobytes(), format="jpeg"))
                self.sent["image"] += 1

    def _send_points(self) -> None:
        """The latest closed submap's Gaussians, when a new one is in the flight folder (at most every 2 s)."""
        if self.flight_dir is None or not self._points.has_sinks():
            return
        from ..submap.format import read_flight

        try:
            stamp = (self.flight_dir / "flight.json").stat().st_mtime_ns
        except OSError:
            return
        if stamp == self._submap_mtime:
            return
        self._submap_mtime = stamp
        on_disk = [e for e in read_flight(self.flight_dir)["submaps"] if e.get("on_disk", True)]
        if not on_disk:
            return
        from ..splat.ply import load_ply

        g = load_ply(self.flight_dir / on_disk[-1]["folder"] / "gaussians.ply")
        self._points.log(point_cloud(g.means.detach().numpy(), g.colors.detach().numpy()))
        self.sent["points"] += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.server.stop()


def point_cloud(xyz: np.ndarray, rgb: np.ndarray):
    """foxglove.PointCloud of (N, 3) points and (N, 3) colors in [0, 1], frame ``world``: x y z float32, rgba uint8."""
    from foxglove.messages import PackedElementField, PackedElementFieldNumericType, PointCloud

    n = len(xyz)
    rows = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgba", "u1", 4)])
    rows["x"], rows["y"], rows["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    rows["rgba"][:, :3] = np.clip(rgb * 255, 0, 255).astype(np.uint8)
    rows["rgba"][:, 3] = 255
    f32, u8 = PackedElementFieldNumericType.Float32, PackedElementFieldNumericType.Uint8
    fields = [PackedElementField(name=c, offset=4 * i, type=f32) for i, c in enumerate("xyz")] + \
        [PackedElementField(name=c, offset=12 + i, type=u8) for i, c in enumerate(("red", "green", "blue", "alpha"))]
    return PointCloud(frame_id="world", point_stride=rows.itemsize, fields=fields, data=rows.tobytes())

