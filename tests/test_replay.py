import os
import time

import numpy as np
import pytest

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


class _SlowLog(McapLogReader):
    """The indoor log without its third frame (a gap), reading each frame taking 5 ms more and the wall time each
    read starts recorded."""

    def __init__(self, path):
        super().__init__(path)
        self.read_starts: list[int] = []

    def __iter__(self):
        frames = super().__iter__()
        while True:
            self.read_starts.append(time.time_ns())
            time.sleep(0.005)
            frame = next(frames, None)
            if frame is not None and frame.index == 2:
                frame = next(frames, None)
            if frame is None:
                return
            yield frame


def test_replay_reads_each_frame_just_before_it_is_due_not_while_the_last_one_is_sent(indoor_log, monkeypatch):
    """In real time the next frame is read shortly before it is due: reading right after a put (decoding images)
    competes with sending the frame just put. The frames still go out on time, after a gap in the log too."""
    import tools.replay

    log = _SlowLog(indoor_log)
    monkeypatch.setattr(tools.replay, "open_sequence", lambda src: log)
    rx = open_session(ZenohConfig(listen=["tcp/127.0.0.1:17453"]))
    tx = open_session(ZenohConfig(connect=["tcp/127.0.0.1:17453"]))
    try:
        r = replay(indoor_log, ZenohConfig(prefix="replayslow"), rate=1.0, session=tx)
    finally:
        tx.close()
        rx.close()
    walls = np.array([w for _, w in r["published"]], dtype=np.int64)
    stamps = np.array([s for s, _ in r["published"]], dtype=np.int64)
    assert r["sent"] == 5
    # On time: each put after the first within 20 ms of the recording's timing (20 Hz, one 100 ms gap: well inside its
    # 50 ms slot; a CI machine under load was seen waking a sleep 11 ms late), measured from the second; the first
    # (its read also opens the log) within 50 ms
    offset_ms = ((walls - walls[0]) - (stamps - stamps[0])) / 1e6
    assert np.all(np.abs(offset_ms[1:] - offset_ms[1]) < 20) and abs(offset_ms[1]) < 50, offset_ms
    # Once the pace is known (from the second put), the next read starts after the put (puts 50 ms apart, a read
    # 5-35 ms depending on the machine), not right after it.
    gaps_ms = (np.array(log.read_starts[2:5]) - walls[1:4]) / 1e6
    assert np.all(gaps_ms > 5), gaps_ms


class _PolicyLog(McapLogReader):
    """The indoor log, noting the scheduling policy of the thread that reads each frame."""

    def __init__(self, path):
        super().__init__(path)
        self.read_policies: list[int] = []

    def __iter__(self):
        for frame in super().__iter__():
            self.read_policies.append(os.sched_getscheduler(0))
            yield frame


class _PolicySession:
    """A real Zenoh session whose publishers note the scheduling policy and priority of the thread at each put."""

    def __init__(self, session):
        self.session, self.put_policies = session, []

    def declare_publisher(self, key, **kw):
        pub, policies = self.session.declare_publisher(key, **kw), self.put_policies

        class Publisher:
            matching_status = pub.matching_status

            def put(self, payload):
                policies.append((os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))
                pub.put(payload)

            def undeclare(self):
                pub.undeclare()

        return Publisher()


@pytest.mark.skipif(not hasattr(os, "sched_getscheduler"), reason="Linux scheduling policies")
def test_in_real_time_frames_are_read_at_normal_priority_and_put_at_the_realtime_one(indoor_log, monkeypatch):
    """The camera driver's part (waiting for the frame's time, the put) runs at SCHED_FIFO ``realtime_priority``;
    reading the log (decoding images) does not, so as not to keep the subscriber's estimator off a core; as fast
    as possible, nothing runs at real-time priority. Where the process may not use SCHED_FIFO, nothing does."""
    import tools.replay
    from onboard.runtime.realtime import RealtimeSection

    with RealtimeSection(9) as refused:
        pass
    rx = open_session(ZenohConfig(listen=["tcp/127.0.0.1:17455"]))
    tx = _PolicySession(open_session(ZenohConfig(connect=["tcp/127.0.0.1:17455"])))
    try:
        for rate, expected in ((1.0, (os.SCHED_OTHER, 0) if refused else (os.SCHED_FIFO, 9)),
                               (0.0, (os.SCHED_OTHER, 0))):
            log = _PolicyLog(indoor_log)
            monkeypatch.setattr(tools.replay, "open_sequence", lambda src: log)
            tx.put_policies.clear()
            r = replay(indoor_log, ZenohConfig(prefix="replayrt", realtime_priority=9), rate=rate, session=tx)
            assert r["sent"] == 6
            assert log.read_policies == [os.SCHED_OTHER] * 6
            assert tx.put_policies == [expected] * 6
    finally:
        tx.session.close()
        rx.close()
