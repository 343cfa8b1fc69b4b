"""A MAVLink peer that answers as an autopilot's EKF would, for the link-check tests: HEARTBEAT, ATTITUDE and
EKF_STATUS_REPORT; with ``fuses`` its flags turn to a relative position solution (and it says so in a STATUSTEXT)
once it has had 10 ODOMETRY, else it stays in constant-position mode."""
from __future__ import annotations

import math
import os
import threading
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402


class FakeAutopilot:
    def __init__(self, port: int, fuses: bool, roll_deg: float = 4.0, pitch_deg: float = -3.0) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=1,
                                               dialect="ardupilotmega")
        self.fuses = fuses
        self.attitude = (math.radians(roll_deg), math.radians(pitch_deg), 0.5)
        self.odometry = 0
        self.origin = None
        self.interval_requests = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        heard, last_beat, last_report, said = False, 0.0, 0.0, False
        while not self._stop.is_set():
            msg = self.conn.recv_match(blocking=True, timeout=0.05)
            if msg is not None:
                heard = True
                kind = msg.get_type()
                self.odometry += kind == "ODOMETRY"
                if kind == "SET_GPS_GLOBAL_ORIGIN":
                    self.origin = (msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1e3)
                if kind == "COMMAND_LONG" and msg.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
                    self.interval_requests.append(int(msg.param1))
            if not heard:  # udpin: it can answer only once it has heard from the other side
                continue
            now = time.monotonic()
            mav = self.conn.mav
            if now - last_beat > 0.5:
                last_beat = now
                mav.heartbeat_send(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0,
                                   mavlink2.MAV_STATE_STANDBY)
                mav.attitude_send(int(now * 1000) % 2**32, *self.attitude, 0, 0, 0)
            if now - last_report > 0.2:
                last_report = now
                fused = self.fuses and self.odometry >= 10
                flags = mavlink2.EKF_ATTITUDE | (mavlink2.EKF_VELOCITY_HORIZ | mavlink2.EKF_POS_HORIZ_REL if fused
                                                 else mavlink2.EKF_CONST_POS_MODE)
                mav.ekf_status_report_send(flags, 0.1, 0.1, 0.1, 0.1, 0.1)
                if fused and not said:
                    said = True
                    mav.statustext_send(mavlink2.MAV_SEVERITY_INFO, b"EKF3 IMU0 is using external nav data")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.conn.close()
