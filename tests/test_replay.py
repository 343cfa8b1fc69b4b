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
