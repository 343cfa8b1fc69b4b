"""Poses to the autopilot: MAVLink 2 ODOMETRY (#331), optional VISION_POSITION_ESTIMATE, HEARTBEAT.

Frames: ODOMETRY goes out in ``MAV_FRAME_LOCAL_FRD`` with child ``MAV_FRAME_BODY_FRD``. The local
FRD frame is the vehicle body (FRD) at the first pose of the flight; positions and the attitude
quaternion are the body's in it; velocity and angular rates are in the body frame. The camera ->
body extrinsic ``rig.T_body_cam`` (camera axes OpenCV: x right, y down, z forward) gives the axis
conversion; its default is a forward-looking camera (body x = camera z, y = camera x, z = camera y).

Quality: the estimator's [0, 1] as 0-100, -1 when tracking is lost (the pose is then a guess and
its covariance unknown: NaN first element, as MAVLink specifies). The covariance grows as quality
falls: sigma = ``position_sigma_m`` / quality (and likewise for rotation).
"""

from __future__ import annotations

import math
import os
import threading
import time
from dataclasses import dataclass
from typing import Optional

import numpy as np

os.environ.setdefault("MAVLINK20", "1")  # ODOMETRY's reset_counter / estimator_type / quality are MAVLink 2 fields
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from ..config import MavlinkConfig  # noqa: E402
from ..geometry.se3 import inverse, rot_to_quat, so3_log  # noqa: E402

ESTIMATOR_TYPE = mavlink2.MAV_ESTIMATOR_TYPE_VISION


@dataclass(frozen=True)
class BodyOdometry:
    """One pose in MAVLink's terms: position (3,) m and quaternion (w, x, y, z) of the body in local FRD;
    velocity (3,) m/s and angular rate (3,) rad/s in the body frame (NaN when unknown)."""

    position: np.ndarray
    quaternion: np.ndarray
    velocity: np.ndarray
    angular_rate: np.ndarray


def upper_triangle(cov: np.ndarray) -> list[float]:
    """A 6x6 covariance -> MAVLink's 21-element row-major upper triangle."""
    return [float(cov[i, j]) for i in range(6) for j in range(i, 6)]


def pose_covariance(quality: float, cfg: MavlinkConfig) -> list[float]:
    """Diagonal covariance (x, y, z, roll, pitch, yaw) from the estimator quality; NaN-first when lost."""
    if quality < 0:
        return [math.nan] + [0.0] * 20
    q = max(quality, 0.05)
    sigma = np.r_[[cfg.position_sigma_m / q] * 3, [math.radians(cfg.rotation_sigma_deg) / q] * 3]
    return upper_triangle(np.diag(sigma**2))


def mavlink_quality(quality: float) -> int:
    """[0, 1] -> 0..100; a negative quality (lost) -> -1."""
    return -1 if quality < 0 else int(round(100 * min(max(quality, 0.0), 1.0)))


class FrdConverter:
    """Camera poses T_world_cam (OpenCV axes) -> body poses in the local FRD frame of the first pose."""

    def __init__(self, T_body_cam: np.ndarray) -> None:
        self.T_body_cam = np.asarray(T_body_cam, dtype=np.float64)
        self.T_cam_body = inverse(self.T_body_cam)
        self._T_local_world: Optional[np.ndarray] = None
        self._previous: Optional[tuple[int, np.ndarray]] = None  # (stamp_ns, T_local_body)

    def reset(self) -> None:
        """Forget the motion history (velocity after a re-initialisation starts afresh); the origin stays."""
        self._previous = None

    def convert(self, stamp_ns: int, T_world_cam: np.ndarray) -> BodyOdometry:
        T_world_body = np.asarray(T_world_cam, dtype=np.float64) @ self.T_cam_body
        if self._T_local_world is None:
            self._T_local_world = inverse(T_world_body)
        T_local_body = self._T_local_world @ T_world_body
        velocity = np.full(3, np.nan)
        rate = np.full(3, np.nan)
        if self._previous is not None and stamp_ns > self._previous[0]:
            dt = (stamp_ns - self._previous[0]) / 1e9
            T_prev = self._previous[1]
            R = T_local_body[:3, :3]
            velocity = R.T @ (T_local_body[:3, 3] - T_prev[:3, 3]) / dt
            rate = so3_log(T_prev[:3, :3].T @ R) / dt
        self._previous = (stamp_ns, T_local_body)
        return BodyOdometry(T_local_body[:3, 3].copy(), rot_to_quat(T_local_body[:3, :3]), velocity, rate)


class MavlinkSender:
    """Sends ODOMETRY (+ VISION_POSITION_ESTIMATE) and HEARTBEAT on one pymavlink connection.

    Send failures (no route, a serial port gone) are counted in ``errors`` with the last reason in
    ``last_error``; they never raise into the caller (a missing autopilot must not stop the process).
    """

    def __init__(self, cfg: MavlinkConfig, T_body_cam: np.ndarray) -> None:
        self.cfg = cfg
        try:
            self.connection = mavutil.mavlink_connection(cfg.connection, source_system=cfg.system_id,
                                                         source_component=cfg.component_id, dialect="common")
        except Exception as e:  # pymavlink raises OSError, SerialException or ValueError by transport
            raise ValueError(f"cannot open MAVLink connection {cfg.connection!r}: {e}") from None
        self.frd = FrdConverter(T_body_cam)
        self.sent = 0
        self.errors = 0
        self.last_error = ""
        self._last_heartbeat = 0.0
        self._lock = threading.Lock()

    def _send(self, fn, *args, **kwargs) -> bool:
        try:
            with self._lock:  # poses (estimator thread) and heartbeats (recorder thread) share the sequence number
                fn(*args, **kwargs)
            return True
        except OSError as e:
            self.errors += 1
            self.last_error = f"{self.cfg.connection}: {e.strerror or e}"
            return False

    def heartbeat(self, now: Optional[float] = None) -> None:
        """HEARTBEAT as an onboard controller, at most ``heartbeat_hz``."""
        now = time.monotonic() if now is None else now
        if now - self._last_heartbeat < 1.0 / self.cfg.heartbeat_hz:
            return
        self._last_heartbeat = now
        self._send(self.connection.mav.heartbeat_send, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                   mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, mavlink2.MAV_STATE_ACTIVE)

    def send_pose(self, stamp_ns: int, T_world_cam: np.ndarray, quality: float, reset_counter: int) -> BodyOdometry:
        """ODOMETRY for one estimate (and VISION_POSITION_ESTIMATE when configured); returns what was sent."""
        if quality < 0:
            self.frd.reset()
        body = self.frd.convert(stamp_ns, T_world_cam)
        usec = int(stamp_ns // 1000)
        reset = int(reset_counter) % 256
        covariance = pose_covariance(quality, self.cfg)
        velocity_cov = [math.nan] + [0.0] * 20 if np.isnan(body.velocity).any() else pose_covariance(quality, self.cfg)
        ok = self._send(self.connection.mav.odometry_send, usec, mavlink2.MAV_FRAME_LOCAL_FRD,
                        mavlink2.MAV_FRAME_BODY_FRD, *body.position.tolist(), body.quaternion.tolist(),
                        *body.velocity.tolist(), *body.angular_rate.tolist(), covariance, velocity_cov,
                        reset, ESTIMATOR_TYPE, mavlink_quality(quality))
        if self.cfg.vision_position_estimate:
            roll, pitch, yaw = quaternion_to_euler(body.quaternion)
            self._send(self.connection.mav.vision_position_estimate_send, usec, *body.position.tolist(),
                       roll, pitch, yaw, covariance, reset)
        self.sent += int(ok)
        return body

    def close(self) -> None:
        self.connection.close()


def quaternion_to_euler(q: np.ndarray) -> tuple[float, float, float]:
    """(w, x, y, z) -> (roll, pitch, yaw) in radians, aerospace ZYX convention."""
    w, x, y, z = (float(v) for v in q)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw
