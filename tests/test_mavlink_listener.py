"""The stand-in autopilot as its own process: receives until SIGTERM, then writes what it got."""
import json
import signal
import subprocess
import sys
import time

import numpy as np

from onboard.config import FORWARD_CAMERA_T_BODY_CAM, MavlinkConfig
from onboard.geometry.se3 import make_pose
from onboard.runtime.mavlink_out import MavlinkSender


def test_listener_process_records_odometry_until_sigterm(tmp_path):
    out = tmp_path / "received.jsonl"
    proc = subprocess.Popen([sys.executable, "-m", "tools.mavlink_listener", "udpin:127.0.0.1:14661", "--out", str(out)],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "listening"
        sender = MavlinkSender(MavlinkConfig(connection="udpout:127.0.0.1:14661"), np.array(FORWARD_CAMERA_T_BODY_CAM))
        before = time.time_ns()
        for i in range(3):
            sender.send_pose(i * 50_000_000, make_pose(np.eye(3), [0, 0, 0.1 * i]), 0.5, 0)
        sender.close()
        time.sleep(0.5)
    finally:
        proc.send_signal(signal.SIGTERM)
        tail, _ = proc.communicate(timeout=10)
    assert proc.returncode == 0 and "3 messages (0 bad)" in tail
    got = [json.loads(line) for line in out.read_text().splitlines()]
    assert [m["mavpackettype"] for m in got] == ["ODOMETRY"] * 3
    assert [m["time_usec"] for m in got] == [0, 50_000, 100_000]
    assert all(m["received_ns"] > before for m in got) and got[2]["x"] > 0.19  # 0.2 m forward in FRD
