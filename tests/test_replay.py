import time

import numpy as np

from onboard.config import ZenohConfig
from onboard.io.mcap_log import McapLogReader
from onboard.runtime.messages import decode_frame
from onboard.runtime.transport import keys, open_session
from tools.replay import replay


def test_replay_publishes_a_log_in_order_at_its_rate(indoor_log):
    rx = open_session(ZenohConfig(listen=["tcp/127.0.0.1:17449"]))
    got = []
    sub = rx.declare_subscriber(keys("replaytest")["stereo"], lambda s: got.append(decode_frame(s.payload.to_bytes())))
    tx = open_session(ZenohConfig(connect=["tcp/127.0.0.1:17449"]))
    try:
        time.sleep(0.5)  # let the peers connect
        r = replay(indoor_log, ZenohConfig(prefix="replaytest"), rate=1.0, encoding="png", session=tx)
        deadline = time.time() + 5
        while len(got) < 6 and time.time() < deadline:
            time.sleep(0.02)
        src = list(McapLogReader(indoor_log))
        assert r["sent"] == 6 and [g.stamp_ns for g in got] == [f.stamp_ns for f in src]
        np.testing.assert_array_equal(got[5].right, src[5].right)
        # Real time: 6 frames at 20 Hz span 0.25 s.
        assert r["seconds"] >= 0.24
    finally:
        sub.undeclare()
        tx.close()
        rx.close()


def test_replay_command_waits_for_the_subscriber_and_writes_publish_times(indoor_log, tmp_path):
    """``lsg replay --wait-for-subscriber S --published FILE``: no frame lost to a route not yet up, and each
    frame's stamp with its wall-clock publish time, in order, for latency measurements."""
    import json
    import subprocess
    import sys

    rx = open_session(ZenohConfig(listen=["tcp/127.0.0.1:17451"]))
    got = []
    sub = rx.declare_subscriber(keys("drone")["stereo"], lambda s: got.append(decode_frame(s.payload.to_bytes())))
    try:
        published = tmp_path / "published.jsonl"
        before = time.time_ns()
        subprocess.run([sys.executable, "-m", "tools.cli", "replay", str(indoor_log), "--connect", "tcp/127.0.0.1:17451",
                        "--wait-for-subscriber", "10", "--published", str(published)], check=True, capture_output=True)
        rows = [json.loads(line) for line in published.read_text().splitlines()]
        deadline = time.time() + 5
        while len(got) < 6 and time.time() < deadline:
            time.sleep(0.02)
        stamps = [f.stamp_ns for f in McapLogReader(indoor_log)]
        assert [r["stamp_ns"] for r in rows] == stamps == [g.stamp_ns for g in got]
        walls = [r["published_ns"] for r in rows]
        assert before < walls[0] and walls == sorted(walls) and walls[-1] - walls[0] >= 0.24e9  # 6 frames at 20 Hz
    finally:
        sub.undeclare()
        rx.close()
