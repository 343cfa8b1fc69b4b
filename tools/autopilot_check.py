"""``lsg autopilot check``: is the autopilot fusing our poses? Run it on the bench or on the vehicle before flying.

1. wait for the autopilot's HEARTBEAT on the link (sending ours, so that a UDP or serial peer learns of us);
2. read its attitude (the local frame's tilt comes from it, see ``onboard/runtime/mavlink_out.py``);
3. set the EKF origin when asked (``mavlink.set_origin``);
4. send ODOMETRY at the rig's rate for ``--seconds``: a stationary pose, or the ground-truth poses of a recorded
   flight (``--flight LOG.mcap``) at their own pace;
5. report what the autopilot says: EKF_STATUS_REPORT (ArduPilot) or ESTIMATOR_STATUS (PX4) flags, STATUSTEXT.

Fused means a relative horizontal position solution (EKF_POS_HORIZ_REL / ESTIMATOR_POS_HORIZ_REL) that is not the
constant-position mode, after our poses started. Exit code 0 when fused, 1 when not, 2 when no autopilot answered.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from onboard.config import Config
from onboard.runtime.mavlink_out import MavlinkSender

POS_HORIZ_REL = mavlink2.EKF_POS_HORIZ_REL  # == ESTIMATOR_POS_HORIZ_REL (8)
CONST_POS_MODE = mavlink2.EKF_CONST_POS_MODE
UNINITIALIZED = mavlink2.EKF_UNINITIALIZED
EKF_FLAG_NAMES = {mavlink2.EKF_ATTITUDE: "attitude", mavlink2.EKF_VELOCITY_HORIZ: "velocity horiz",
                  mavlink2.EKF_VELOCITY_VERT: "velocity vert", POS_HORIZ_REL: "pos horiz rel",
                  mavlink2.EKF_POS_HORIZ_ABS: "pos horiz abs", mavlink2.EKF_POS_VERT_ABS: "pos vert abs",
                  mavlink2.EKF_POS_VERT_AGL: "pos vert agl", CONST_POS_MODE: "const pos mode",
                  mavlink2.EKF_PRED_POS_HORIZ_REL: "pred pos horiz rel",
                  mavlink2.EKF_PRED_POS_HORIZ_ABS: "pred pos horiz abs", UNINITIALIZED: "uninitialized"}


@dataclass
class CheckResult:
    """heartbeat: (MAV_TYPE, MAV_AUTOPILOT) or None; attitude_deg: (roll, pitch, yaw) or None; flags: the last EKF /
    estimator flags seen after sending started (None: none came); texts: STATUSTEXT received; sent: ODOMETRY."""

    heartbeat: Optional[tuple[int, int]] = None
    attitude_deg: Optional[tuple[float, float, float]] = None
    flags: Optional[int] = None
    flags_from: str = ""
    texts: list[str] = field(default_factory=list)
    sent: int = 0
    origin_set: bool = False

    @property
    def fused(self) -> bool:
        return self.flags is not None and bool(self.flags & POS_HORIZ_REL) and \
            not self.flags & (CONST_POS_MODE | UNINITIALIZED)

    def report(self) -> list[str]:
        if self.heartbeat is None:
            return ["no HEARTBEAT from an autopilot: check the port, the baud rate and the system id (mavlink.system_id)"]
        kind = {mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA: "ArduPilot", mavlink2.MAV_AUTOPILOT_PX4: "PX4"}.get(
            self.heartbeat[1], f"autopilot type {self.heartbeat[1]}")
        lines = [f"autopilot: {kind} (MAV_TYPE {self.heartbeat[0]})"]
        lines.append("attitude: none received (the local frame falls back to a level start)" if self.attitude_deg is None
                     else "attitude: roll {:.1f}, pitch {:.1f}, yaw {:.1f} deg".format(*self.attitude_deg))
        if self.origin_set:
            lines.append("EKF origin: set (SET_GPS_GLOBAL_ORIGIN)")
        lines.append(f"ODOMETRY sent: {self.sent}")
        if self.flags is None:
            lines.append("EKF: no EKF_STATUS_REPORT / ESTIMATOR_STATUS received after the poses started")
        else:
            names = [n for bit, n in EKF_FLAG_NAMES.items() if self.flags & bit]
            lines.append(f"EKF ({self.flags_from}) flags 0x{self.flags:x}: {', '.join(names) or 'none'}")
        lines += [f"STATUSTEXT: {t}" for t in self.texts]
        lines.append("FUSED: the autopilot uses the poses" if self.fused else
                     "NOT FUSED: the autopilot does not use the poses (see its EK3_SRC1_* / VISO_* or EKF2_EV_CTRL "
                     "parameters, the origin, and the flags above)")
        return lines


def _poses(flight: Optional[str], seconds: float, rate_hz: float) -> list[tuple[float, np.ndarray]]:
    """(seconds from start, T_world_cam): a stationary camera, or a recorded flight's ground truth."""
    if flight is None:
        return [(i / rate_hz, np.eye(4)) for i in range(int(seconds * rate_hz))]
    from onboard.io.mcap_log import read_ground_truth

    stamps, poses = read_ground_truth(Path(flight))
    t = (stamps - stamps[0]) / 1e9
    keep = t <= seconds
    return list(zip(t[keep], poses[keep]))


def check(cfg: Config, seconds: float = 10.0, flight: Optional[str] = None, heartbeat_timeout_s: float = 10.0,
          progress: Callable[[str], None] = lambda m: None) -> CheckResult:
    """Run the check over ``cfg.mavlink`` (the connection, system id, origin) with ``cfg.rig``'s mounting."""
    result = CheckResult()
    sender = MavlinkSender(cfg.mavlink.model_copy(update={"attitude_from_autopilot": True}), cfg.rig.T_body_cam_matrix)
    link = sender.link
    try:
        deadline = time.monotonic() + heartbeat_timeout_s
        progress(f"waiting up to {heartbeat_timeout_s:g} s for the autopilot's HEARTBEAT on {cfg.mavlink.connection}")
        while link.heartbeat is None and time.monotonic() < deadline:
            sender.heartbeat()
            time.sleep(0.05)
        if link.heartbeat is None:
            return result
        result.heartbeat = link.heartbeat[1:]
        deadline = time.monotonic() + 3.0
        while link.attitude is None and time.monotonic() < deadline:
            sender.heartbeat()
            time.sleep(0.05)
        if link.attitude is not None:
            result.attitude_deg = tuple(float(np.degrees(a)) for a in link.attitude[1:])
        result.origin_set = cfg.mavlink.set_origin is not None  # sent at the first HEARTBEAT
        poses = _poses(flight, seconds, cfg.rig.rate_hz)
        progress(f"sending {len(poses)} ODOMETRY over {poses[-1][0] if poses else 0:.1f} s")
        started = time.monotonic()
        t0_ns = time.time_ns()
        for t, T in poses:
            wait = started + t - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            sender.send_pose(t0_ns + int(t * 1e9), T, 1.0, 0)
            sender.heartbeat()
            result.sent += 1
        time.sleep(1.0)  # the autopilot's next report
        for name, flags in (("EKF_STATUS_REPORT", link.ekf_flags), ("ESTIMATOR_STATUS", link.estimator_flags)):
            if flags is not None and flags[0] >= started:
                result.flags, result.flags_from = flags[1], name
        result.texts = [text for when, _, text in link.statustext if when >= started - heartbeat_timeout_s]
        return result
    finally:
        sender.close()
