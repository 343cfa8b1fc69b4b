"""Poses to the autopilot: MAVLink 2 ODOMETRY (#331), optional VISION_POSITION_ESTIMATE, HEARTBEAT.

Frames: ODOMETRY goes out in ``MAV_FRAME_LOCAL_FRD`` with child ``MAV_FRAME_BODY_FRD``. The local
FRD frame is gravity-aligned, as MAVLink defines it: origin at the first pose of the flight, z down
along gravity, x the vehicle's heading there in the horizontal plane. Its tilt comes from the
autopilot's attitude (ATTITUDE / ATTITUDE_QUATERNION on the same link) when one has arrived, else
the vehicle is taken as level at the first pose and ``rig.T_body_cam`` (the camera's real mounting
in the body, camera axes OpenCV: x right, y down, z forward) says how the camera sits in it. On a
re-initialisation (quality < 0) the tilt is taken again from the autopilot's attitude, position and
heading kept. Positions and the attitude quaternion are the body's in the local frame; velocity and
angular rates are in the body frame.

Velocity: a least-squares fit over the poses of the last ``mavlink.velocity_window_s`` (quadratic
from 4 poses, linear from 3), its derivative at the newest pose; its sigma: what the fit's residuals
give and ``mavlink.velocity_sigma_mps`` (the fit's lag in agile flight) in quadrature. Two poses:
their difference, with the pose sigmas' variance.

Quality: the estimator's [0, 1] as 1-100 (never 0, MAVLink's "unknown"), -1 when tracking is lost
(the pose is then a guess and its covariance unknown: NaN first element, as MAVLink specifies).
The pose covariance grows as quality falls: sigma = ``position_sigma_m`` / quality (and likewise
for rotation).
"""

from __future__ import annotations

import collections
import logging
import math
import os
import threading
import time
from dataclasses import dataclass
from typing import Optional

import numpy as np

os.environ.setdefault("MAVLINK20", "1")  # ODOMETRY's reset_counter / estimator_type / quality are MAVLink 2 fields
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402 (common + EKF_STATUS_REPORT)

from ..config import MavlinkConfig  # noqa: E402
from ..geometry.se3 import inverse, make_pose, rot_to_quat, so3_log  # noqa: E402
from ..config import ConfigError

log = logging.getLogger(__name__)
ESTIMATOR_TYPE = mavlink2.MAV_ESTIMATOR_TYPE_VISION
ATTITUDE_FRESH_S = 1.0  # an autopilot attitude older than this is not used


@dataclass(frozen=True)
class BodyOdometry:
    """One pose in MAVLink's terms: position (3,) m and quaternion (w, x, y, z) of the body in local FRD;
    velocity (3,) m/s and angular rate (3,) rad/s in the body frame (NaN when unknown)."""

    position: np.ndarray
    quaternion: np.ndarray
    velocity: np.ndarray
    angular_rate: np.ndarray
    velocity_sigma: float = math.nan  # m/s per axis (NaN: unknown)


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
    """[0, 1] -> 1..100 (0 is MAVLink's "unknown": never sent for a pose); a negative quality (lost) -> -1."""
    return -1 if quality < 0 else max(1, int(round(100 * min(max(quality, 0.0), 1.0))))


def tilt(roll: float, pitch: float, yaw: float = 0.0) -> np.ndarray:
    """R (3, 3) of aerospace ZYX Euler angles: Rz(yaw) Ry(pitch) Rx(roll), body FRD in a level frame."""
    cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), \
        math.sin(yaw)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def velocity_fit(t: np.ndarray, p: np.ndarray, position_sigma_m: float) -> tuple[np.ndarray, float]:
    """Velocity (3,) at the last of the times ``t`` (N,) s of positions ``p`` (N, 3) and its per-axis sigma: a
    quadratic fit from 4 points, linear from 3, with the sigma its residuals give (the poses' noise through the
    fit); the difference of 2, with the sigma ``position_sigma_m`` on both gives."""
    if len(t) == 2:
        return (p[1] - p[0]) / (t[1] - t[0]), math.sqrt(2) * position_sigma_m / (t[1] - t[0])
    tt = t - t[-1]
    degree = 2 if len(t) >= 4 else 1
    A = np.vander(tt, degree + 1)  # columns t^degree ... t^0: the derivative at 0 is the t^1 coefficient
    coef, *_ = np.linalg.lstsq(A, p, rcond=None)
    dof = len(t) - (degree + 1)
    s2 = float(((p - A @ coef) ** 2).sum() / (3 * dof)) if dof > 0 else position_sigma_m ** 2
    return coef[degree - 1], math.sqrt(s2 * float(np.linalg.inv(A.T @ A)[degree - 1, degree - 1]))


class FrdConverter:
    """Camera poses T_world_cam (OpenCV axes) -> body poses in the gravity-aligned local FRD frame (see the module
    docstring). velocity_window_s: the velocity fit's window (0: the difference of the last two poses)."""

    def __init__(self, T_body_cam: np.ndarray, velocity_window_s: float = 0.4, position_sigma_m: float = 0.02,
                 velocity_sigma_mps: float = 0.08) -> None:
        """position_sigma_m: the poses' sigma (the two-pose difference's); velocity_sigma_mps: the fit's own error in
        agile flight (its lag), added in quadrature to what its residuals say."""
        self.T_body_cam = np.asarray(T_body_cam, dtype=np.float64)
        self.T_cam_body = inverse(self.T_body_cam)
        self.velocity_window_s = velocity_window_s
        self.position_sigma_m = position_sigma_m
        self.velocity_sigma_mps = velocity_sigma_mps
        self._T_local_world: Optional[np.ndarray] = None
        self._history: collections.deque = collections.deque()  # (t_s, p_local (3,))
        self._previous: Optional[tuple[int, np.ndarray]] = None  # (stamp_ns, T_local_body)
        self._attitude: Optional[tuple[float, float]] = None  # (roll, pitch) to align with at the next pose
        self.alignment = "level at start (rig.T_body_cam)"

    def align(self, roll: float, pitch: float) -> None:
        """Take the body's tilt (the autopilot's roll and pitch, rad) at the next pose: it sets the local frame's
        tilt at the first pose, re-aligns it (position and heading kept) at a later one."""
        self._attitude = (float(roll), float(pitch))

    def reset(self) -> None:
        """Forget the motion history (velocity after a re-initialisation starts afresh); the origin stays."""
        self._previous = None
        self._history.clear()

    def _local_world(self, T_world_body: np.ndarray) -> np.ndarray:
        """The world -> local FRD transform, (re)aligned when an attitude is pending."""
        if self._T_local_world is None:
            roll, pitch = self._attitude or (0.0, 0.0)
            self.alignment = "the autopilot's attitude" if self._attitude else self.alignment
            self._T_local_world = make_pose(tilt(roll, pitch), np.zeros(3)) @ inverse(T_world_body)
        elif self._attitude is not None:
            old = self._T_local_world @ T_world_body
            yaw = math.atan2(old[1, 0], old[0, 0])
            new = make_pose(tilt(*self._attitude, yaw), old[:3, 3])
            self._T_local_world = new @ inverse(T_world_body)
            log.info("local FRD frame re-aligned to the autopilot's attitude (roll %.1f, pitch %.1f deg)",
                     *np.degrees(self._attitude))
        self._attitude = None
        return self._T_local_world

    def convert(self, stamp_ns: int, T_world_cam: np.ndarray) -> BodyOdometry:
        T_world_body = np.asarray(T_world_cam, dtype=np.float64) @ self.T_cam_body
        T_local_body = self._local_world(T_world_body) @ T_world_body
        R, position = T_local_body[:3, :3], T_local_body[:3, 3]
        velocity = np.full(3, np.nan)
        rate = np.full(3, np.nan)
        sigma = math.nan
        t = stamp_ns / 1e9
        if self._history and t <= self._history[-1][0]:
            self._history.clear()  # time went back: a new motion history
        self._history.append((t, position.copy()))
        while len(self._history) > 2 and t - self._history[0][0] > max(self.velocity_window_s, 1e-9):
            self._history.popleft()
        if self.velocity_window_s <= 0:
            while len(self._history) > 2:
                self._history.popleft()
        if len(self._history) >= 2:
            times = np.array([h[0] for h in self._history])
            v_local, sigma = velocity_fit(times, np.array([h[1] for h in self._history]), self.position_sigma_m)
            if len(times) > 2:
                sigma = math.hypot(sigma, self.velocity_sigma_mps)
            velocity = R.T @ v_local
        if self._previous is not None and stamp_ns > self._previous[0]:
            dt = (stamp_ns - self._previous[0]) / 1e9
            rate = so3_log(self._previous[1][:3, :3].T @ R) / dt
        self._previous = (stamp_ns, T_local_body)
        return BodyOdometry(position.copy(), rot_to_quat(R), velocity, rate, sigma)


class AutopilotLink:
    """What the autopilot sends back on the link, read in a thread of its own: its HEARTBEAT, attitude (ATTITUDE or
    ATTITUDE_QUATERNION), EKF_STATUS_REPORT / ESTIMATOR_STATUS flags and STATUSTEXT. Only the vehicle's
    (``system_id``) autopilot component (1) is listened to. on_heartbeat: called once, at its first HEARTBEAT."""

    AUTOPILOT_COMPONENT = mavlink2.MAV_COMP_ID_AUTOPILOT1

    def __init__(self, connection, system_id: int, on_heartbeat=None) -> None:
        self.connection = connection
        self.system_id = system_id
        self.on_heartbeat = on_heartbeat
        self.heartbeat: Optional[tuple[float, int, int]] = None  # (monotonic s, MAV_TYPE, MAV_AUTOPILOT)
        self.attitude: Optional[tuple[float, float, float, float]] = None  # (monotonic s, roll, pitch, yaw) rad
        self.ekf_flags: Optional[tuple[float, int]] = None  # (monotonic s, EKF_STATUS_REPORT flags)
        self.estimator_flags: Optional[tuple[float, int]] = None  # (monotonic s, ESTIMATOR_STATUS flags)
        self.statustext: collections.deque = collections.deque(maxlen=50)  # (monotonic s, severity, text)
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mavlink-receive", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        types = ["HEARTBEAT", "ATTITUDE", "ATTITUDE_QUATERNION", "EKF_STATUS_REPORT", "ESTIMATOR_STATUS", "STATUSTEXT"]
        while not self._closed.is_set():
            try:
                msg = self.connection.recv_match(type=types, blocking=True, timeout=0.2)
            except Exception:  # a closed or broken link: stop listening, sending goes on (and counts its errors)
                if self._closed.is_set():
                    return
                time.sleep(0.2)
                continue
            if msg is not None:
                self._take(msg)

    def _take(self, msg) -> None:
        if msg.get_srcSystem() != self.system_id or msg.get_srcComponent() != self.AUTOPILOT_COMPONENT:
            return
        now = time.monotonic()
        kind = msg.get_type()
        if kind == "HEARTBEAT" and msg.autopilot != mavlink2.MAV_AUTOPILOT_INVALID:
            first = self.heartbeat is None
            self.heartbeat = (now, msg.type, msg.autopilot)
            if first and self.on_heartbeat is not None:
                self.on_heartbeat()
        elif kind == "ATTITUDE":
            self.attitude = (now, msg.roll, msg.pitch, msg.yaw)
        elif kind == "ATTITUDE_QUATERNION":
            self.attitude = (now, *quaternion_to_euler(np.array([msg.q1, msg.q2, msg.q3, msg.q4])))
        elif kind == "EKF_STATUS_REPORT":
            self.ekf_flags = (now, int(msg.flags))
        elif kind == "ESTIMATOR_STATUS":
            self.estimator_flags = (now, int(msg.flags))
        elif kind == "STATUSTEXT":
            self.statustext.append((now, int(msg.severity), str(msg.text)))

    def fresh_attitude(self, max_age_s: float = ATTITUDE_FRESH_S) -> Optional[tuple[float, float]]:
        """(roll, pitch) rad of the autopilot's latest attitude if it is recent, else None."""
        a = self.attitude
        return (a[1], a[2]) if a is not None and time.monotonic() - a[0] <= max_age_s else None

    def close(self) -> None:
        self._closed.set()
        self._thread.join(1.0)


class MavlinkSender:
    """Sends ODOMETRY (+ VISION_POSITION_ESTIMATE) and HEARTBEAT on one pymavlink connection, and listens to the
    autopilot on it (:class:`AutopilotLink`) for the local frame's tilt.

    At the autopilot's first HEARTBEAT it asks for ATTITUDE (10 Hz) and EKF_STATUS_REPORT (2 Hz) and, with
    ``mavlink.set_origin``, sets the EKF origin (SET_GPS_GLOBAL_ORIGIN). Send failures (no route, a serial port gone)
    are counted in ``errors`` with the last reason in ``last_error``; they never raise into the caller (a missing
    autopilot must not stop the process).
    """

    def __init__(self, cfg: MavlinkConfig, T_body_cam: np.ndarray) -> None:
        self.cfg = cfg
        try:
            self.connection = mavutil.mavlink_connection(cfg.connection, source_system=cfg.system_id,
                                                         source_component=cfg.component_id, dialect="ardupilotmega")
        except Exception as e:  # pymavlink raises OSError, SerialException or ValueError by transport
            raise ConfigError(f"cannot open MAVLink connection {cfg.connection!r}: {e}") from None
        self.frd = FrdConverter(T_body_cam, cfg.velocity_window_s, cfg.position_sigma_m, cfg.velocity_sigma_mps)
        self.sent = 0
        self.errors = 0
        self.last_error = ""
        self._last_heartbeat = 0.0
        self._lock = threading.Lock()
        self._first_pose = True
        self.link = AutopilotLink(self.connection, cfg.system_id, self._on_autopilot) \
            if cfg.attitude_from_autopilot or cfg.set_origin else None

    def _send(self, fn, *args, **kwargs) -> bool:
        try:
            with self._lock:  # poses (estimator thread) and heartbeats (recorder thread) share the sequence number
                fn(*args, **kwargs)
            return True
        except OSError as e:
            self.errors += 1
            self.last_error = f"{self.cfg.connection}: {e.strerror or e}"
            return False

    def _on_autopilot(self) -> None:
        """The autopilot's first HEARTBEAT: ask for its attitude and EKF status, set the origin when configured."""
        mav = self.connection.mav
        for message_id, hz in ((mavlink2.MAVLINK_MSG_ID_ATTITUDE, 10.0), (mavlink2.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 2.0)):
            self._send(mav.command_long_send, self.cfg.system_id, AutopilotLink.AUTOPILOT_COMPONENT,
                       mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, message_id, 1e6 / hz, 0, 0, 0, 0, 0)
        if self.cfg.set_origin:
            self.set_origin(*self.cfg.set_origin)

    def set_origin(self, latitude_deg: float, longitude_deg: float, altitude_m: float) -> None:
        """SET_GPS_GLOBAL_ORIGIN: the EKF's origin (ArduPilot needs one to fly on external navigation alone)."""
        self._send(self.connection.mav.set_gps_global_origin_send, self.cfg.system_id, int(round(latitude_deg * 1e7)),
                   int(round(longitude_deg * 1e7)), int(round(altitude_m * 1000)), int(time.time() * 1e6))
        log.info("EKF origin set to %.7f, %.7f, %.1f m", latitude_deg, longitude_deg, altitude_m)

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
        if (self._first_pose or quality < 0) and self.link is not None and self.cfg.attitude_from_autopilot:
            attitude = self.link.fresh_attitude()
            if attitude is not None:
                self.frd.align(*attitude)
        self._first_pose = False
        body = self.frd.convert(stamp_ns, T_world_cam)
        usec = int(stamp_ns // 1000)
        reset = int(reset_counter) % 256
        covariance = pose_covariance(quality, self.cfg)
        ok = self._send(self.connection.mav.odometry_send, usec, mavlink2.MAV_FRAME_LOCAL_FRD,
                        mavlink2.MAV_FRAME_BODY_FRD, *body.position.tolist(), body.quaternion.tolist(),
                        *body.velocity.tolist(), *body.angular_rate.tolist(), covariance,
                        self._velocity_covariance(body, quality), reset, ESTIMATOR_TYPE, mavlink_quality(quality))
        if self.cfg.vision_position_estimate:
            roll, pitch, yaw = quaternion_to_euler(body.quaternion)
            self._send(self.connection.mav.vision_position_estimate_send, usec, *body.position.tolist(),
                       roll, pitch, yaw, covariance, reset)
        self.sent += int(ok)
        return body

    def _velocity_covariance(self, body: BodyOdometry, quality: float) -> list[float]:
        """Velocity variance from its fit (its residuals and its lag: no quality scaling), angular rates' from the
        rotation sigma over the fit's time scale, grown as the quality falls; NaN-first when unknown."""
        if quality < 0 or np.isnan(body.velocity).any() or not math.isfinite(body.velocity_sigma):
            return [math.nan] + [0.0] * 20
        per_second = body.velocity_sigma / self.cfg.position_sigma_m  # how the fit turns pose noise into a rate
        rate = math.radians(self.cfg.rotation_sigma_deg) * per_second / max(quality, 0.05)
        return upper_triangle(np.diag([body.velocity_sigma ** 2] * 3 + [rate ** 2] * 3))

    def close(self) -> None:
        if self.link is not None:
            self.link.close()
        self.connection.close()


def quaternion_to_euler(q: np.ndarray) -> tuple[float, float, float]:
    """(w, x, y, z) -> (roll, pitch, yaw) in radians, aerospace ZYX convention."""
    w, x, y, z = (float(v) for v in q)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw
