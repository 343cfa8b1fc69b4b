"""The onboard process on loopback with the real parts: Zenoh publisher -> onboard (real odometry) ->
MAVLink receiver (pymavlink over UDP), the flight log, and what happens with bad input."""
import os
import struct
import time

import numpy as np
import pytest
import zenoh

from onboard.config import load_config
from onboard.frontend.odometry import StereoOdometry
from onboard.io.images import encode_png
from onboard.runtime.flight_log import read_flight_log
from onboard.runtime.mavlink_out import FrdConverter
from onboard.runtime.messages import FrameMessage, decode_status, encode_frame
from onboard.runtime.process import OnboardProcess
from onboard.runtime.realtime import ZENOH_THREAD
from onboard.runtime.transport import keys, open_session
from onboard.config import ZenohConfig
from tools.mavlink_listener import MavlinkListener
from tools.sim.simulator import StereoSimulator

from .conftest import REPO, may_use_fifo

ZENOH_PORT, MAVLINK_PORT = 17461, 14661


def _cfg(zenoh_port, mavlink_port, *extra):
    return load_config(REPO / "configs" / "sim_indoor.yaml", [
        "rig.width=320", "rig.height=240", "rig.cx=159.5", "rig.cy=119.5", "rig.fx=190.0", "rig.fy=190.0",
        "stereo.num_disparities=64", "sim.trajectory.start_s=10.0", "sim.trajectory.num_frames=24",
        f"zenoh.listen=['tcp/127.0.0.1:{zenoh_port}']", f"mavlink.connection=udpout:127.0.0.1:{mavlink_port}",
        "runtime.status_hz=5", *extra])


@pytest.fixture(scope="module")
def flight():
    cfg = _cfg(0, 0)
    return list(StereoSimulator(cfg))


class Publisher:
    """A camera driver on Zenoh: publishes encoded frames to the onboard process."""

    def __init__(self, port):
        self.session = open_session(ZenohConfig(connect=[f"tcp/127.0.0.1:{port}"]))
        # blocking: the burst test is about the onboard queue's drops, not Zenoh's own under congestion
        self.pub = self.session.declare_publisher(keys("drone")["stereo"], congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.time() + 5
        while not self.pub.matching_status.matching and time.time() < deadline:
            time.sleep(0.01)
        assert self.pub.matching_status.matching, "the onboard subscriber never appeared"

    def send(self, payload: bytes, pause: float = 0.0):
        self.pub.put(payload)
        time.sleep(pause)

    def close(self):
        self.pub.undeclare()
        self.session.close()


def _frame_bytes(f, **kw):
    return encode_frame(FrameMessage(f.stamp_ns, f.left, f.right), **kw)


def _wait(cond, timeout=20.0):
    deadline = time.time() + timeout
    while not cond() and time.time() < deadline:
        time.sleep(0.02)
    return cond()


class _ThreadRecordingProcess(OnboardProcess):
    """The onboard process, noting the name of each thread its receiving callback runs in, and the scheduling policy
    and priority of each ODOMETRY send."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.receiving_threads = set()
        self.send_policies = []
        send = self.mavlink.send_pose

        def noted(*args):
            self.send_policies.append((os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))
            return send(*args)

        self.mavlink.send_pose = noted
        self.estimate_policies = []
        estimate = self.estimator.process

        def estimated(frame):
            self.estimate_policies.append((os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))
            return estimate(frame)

        self.estimator.process = estimated

    def _on_frame(self, sample):
        self.receiving_threads.add(open("/proc/thread-self/comm").read().strip())
        super()._on_frame(sample)


def _run(tmp_path, frames_or_payloads, zport, mport, pause=0.12, *extra, process_type=OnboardProcess, wrap=None):
    """Publish the payloads into a real OnboardProcess (odometry wrapped by ``wrap`` if given) over loopback Zenoh,
    MAVLink to a real receiver; returns (config, final status, receiver, statuses seen on Zenoh, process)."""
    cfg = _cfg(zport, mport, *extra)
    listener = MavlinkListener(f"udpin:127.0.0.1:{mport}").start()
    estimator = StereoOdometry(cfg) if wrap is None else wrap(StereoOdometry(cfg))
    process = process_type(cfg, estimator, log_path=tmp_path / "onboard.mcap").start()
    statuses = []
    watcher = open_session(ZenohConfig(connect=[f"tcp/127.0.0.1:{zport}"]))
    sub = watcher.declare_subscriber(keys("drone")["status"], lambda s: statuses.append(decode_status(s.payload.to_bytes())))
    pub = Publisher(zport)
    handled = lambda: process.counts["processed"] + sum(process.counts[k] for k in OnboardProcess.SKIP_KINDS) \
        + process.queue.dropped  # noqa: E731
    try:
        for i, p in enumerate(frames_or_payloads):
            pub.send(p, pause)
            if i == 0 and pause > 0:  # paced: the first frame (the first keyframe, models warming up) is slow
                _wait(lambda: handled() >= 1)
        expected = len(frames_or_payloads)
        _wait(lambda: handled() >= expected)
        time.sleep(0.3)
    finally:
        pub.close()
        final = process.stop()
        sub.undeclare()
        watcher.close()
        time.sleep(0.2)
        listener.stop()
    return cfg, final, listener, statuses, process


def test_frames_in_poses_out_match_the_estimator_and_the_log(tmp_path, flight):
    frames = flight[:16]
    # every pose is compared here: none withheld as stale when a cold start makes the first frame slow (staleness
    # has its own test)
    cfg, final, listener, statuses, process = _run(tmp_path, [_frame_bytes(f) for f in frames], ZENOH_PORT,
                                                   MAVLINK_PORT, 0.12, "mavlink.max_age_ms=5000",
                                                   process_type=_ThreadRecordingProcess)
    odo = listener.of_type("ODOMETRY")
    assert final["frames"]["processed"] == 16 and final["frames"]["dropped_queue"] == 0
    assert len(odo) == 16
    assert [m["time_usec"] for m in odo] == [f.stamp_ns // 1000 for f in frames]
    assert all(m["frame_id"] == 20 and m["child_frame_id"] == 12 for m in odo)
    assert all(abs(np.linalg.norm(m["q"]) - 1) < 1e-5 for m in odo)
    assert all(m["reset_counter"] == 0 and 0 < m["quality"] <= 100 for m in odo)
    # the poses sent are the estimator's, converted to FRD: rebuild them from the flight log
    records = read_flight_log(tmp_path / "onboard.mcap")
    assert len(records["/slam/odometry"]) == 16 and records["/slam/status"]
    np.testing.assert_allclose([[m["x"], m["y"], m["z"]] for m in odo],
                               [r["position_frd"] for r in records["/slam/odometry"]], atol=1e-5)
    # and they follow the ground truth: the body moved as the simulated drone did
    frd = FrdConverter(cfg.rig.T_body_cam_matrix)
    truth = [frd.convert(f.stamp_ns, f.T_world_cam).position for f in frames]
    err = np.linalg.norm(np.array([[m["x"], m["y"], m["z"]] for m in odo]) - np.array(truth), axis=1)
    assert err.max() < 0.05
    assert listener.of_type("HEARTBEAT")
    assert any(s["tracking"] == "ok" for s in statuses)
    assert final["latency_receive_to_mavlink"]["p50_ms"] > 0
    # each frame's stages in the log add up: receive -> queue -> decode -> estimator -> ODOMETRY sent
    for r in records["/slam/odometry"]:
        stages = [r["queue_ms"], r["decode_ms"], r["compute_ms"], r["send_ms"], r["pose_put_ms"]]
        assert min(stages) >= 0 and r["compute_ms"] > 0
        assert r["latency_ms"] == pytest.approx(sum(stages[:4]), abs=1e-3)
        assert r["sent_ns"] - r["received_ns"] == pytest.approx(r["latency_ms"] * 1e6, abs=1)
    # the callback runs in Zenoh's own receiving threads (no hand-off to a Python thread), and the status says
    # how Zenoh's threads are scheduled
    assert process.receiving_threads and all(ZENOH_THREAD.fullmatch(n) for n in process.receiving_threads)
    assert sum(final["zenoh_threads"].values()) >= 4
    # ODOMETRY goes out at zenoh.realtime_priority (where this process may use it), the thread is normal otherwise
    rt = (os.SCHED_FIFO, cfg.zenoh.realtime_priority) if may_use_fifo() else (os.SCHED_OTHER, 0)
    assert process.send_policies == [rt] * 16
    # the frame-rate estimator computes at runtime.estimator_priority: another program cannot take its core
    est = (os.SCHED_FIFO, cfg.runtime.estimator_priority) if may_use_fifo() else (os.SCHED_OTHER, 0)
    assert process.estimate_policies == [est] * 16 and cfg.runtime.estimator_priority < cfg.zenoh.realtime_priority
    if may_use_fifo():
        fifo = f"SCHED_FIFO {cfg.zenoh.realtime_priority}"
        assert final["zenoh_threads"] == {fifo: sum(final["zenoh_threads"].values())}


def test_corrupt_wrong_size_and_out_of_order_frames_are_skipped_and_told(tmp_path, flight):
    f = flight
    good = [_frame_bytes(x) for x in f[:6]]
    corrupt = bytearray(good[3])
    corrupt[0:4] = b"XXXX"
    small = encode_frame(FrameMessage(f[4].stamp_ns - 1, f[4].left[:100, :100].copy(), f[4].right[:100, :100].copy()))
    truncated = good[4][:-1000]
    payloads = good[:3] + [bytes(corrupt), small, truncated, good[2], good[4], good[5]]
    _, final, listener, _, _ = _run(tmp_path, payloads, ZENOH_PORT + 1, MAVLINK_PORT + 1)
    counts = final["frames"]
    assert counts["corrupt"] == 2 and counts["wrong_size"] == 1 and counts["out_of_order"] == 1
    assert counts["processed"] == 5
    assert "bad magic" in final["skip_reasons"]["corrupt"] or "bytes" in final["skip_reasons"]["corrupt"]
    assert "the rig is 320x240" in final["skip_reasons"]["wrong_size"]
    assert len(listener.of_type("ODOMETRY")) == 5


FRAME_HEADER = struct.Struct("<4sBBHqIHHBBxxII")  # the documented wire layout (onboard/runtime/messages.py)


def _png_frame(stamp_ns, left_png: bytes, right_png: bytes, w=320, h=240, c=1) -> bytes:
    """A PNG-encoded stereo frame message built by hand, so that its images can be anything."""
    return FRAME_HEADER.pack(b"LSGF", 1, 1, 0, stamp_ns, 0, w, h, c, 0, len(left_png), len(right_png)) \
        + left_png + right_png


def _forged_png_size(png: bytes, w: int, h: int) -> bytes:
    """The PNG with its IHDR claiming w x h (the chunk's CRC left stale: it must be refused before decoding)."""
    return png[:16] + struct.pack(">II", w, h) + png[24:]


class FailsOn:
    """The odometry, raising on the frames whose stamps are given (an injected estimator failure)."""

    def __init__(self, odometry, stamps, error=RuntimeError):
        self.odometry, self.stamps, self.error = odometry, set(stamps), error

    def process(self, frame):
        if frame.stamp_ns in self.stamps:
            self.stamps.discard(frame.stamp_ns)
            raise self.error("injected failure")
        return self.odometry.process(frame)

    def close(self):
        self.odometry.close()


def test_malformed_frames_and_an_estimator_failure_are_skipped_and_the_next_frame_gets_its_pose(tmp_path, flight):
    f = flight
    png = [encode_png(x.left) for x in f[:8]]
    payloads = [_frame_bytes(x) for x in f[:3]] + [
        _png_frame(f[3].stamp_ns, b"", png[3]),  # a 0-byte left image
        _png_frame(f[4].stamp_ns, _forged_png_size(png[4], 40000, 40000), png[4]),  # a PNG claiming 40000x40000
        _png_frame(f[4].stamp_ns + 1, png[4], png[4], w=40000, h=40000),  # a frame header claiming it
        _frame_bytes(f[5]),  # the estimator raises on this one
        _frame_bytes(f[6]), _frame_bytes(f[7])]
    _, final, listener, statuses, process = _run(tmp_path, payloads, ZENOH_PORT + 7, MAVLINK_PORT + 7,
                                                 wrap=lambda odo: FailsOn(odo, [f[5].stamp_ns]))
    counts = final["frames"]
    assert counts["corrupt"] == 2 and counts["wrong_size"] == 1 and counts["estimator_error"] == 1
    assert counts["processed"] == 5 and counts["estimator_restarts"] == 0
    assert "0 bytes" in final["skip_reasons"]["corrupt"] or "40000x40000" in final["skip_reasons"]["corrupt"]
    assert "40000x40000x1, the rig is 320x240x1" in final["skip_reasons"]["wrong_size"]
    assert "RuntimeError: injected failure" in final["skip_reasons"]["estimator_error"]
    # every good frame got its pose, the ones after the bad ones included
    assert [m["time_usec"] for m in listener.of_type("ODOMETRY")] == [x.stamp_ns // 1000 for x in f[:3] + f[6:8]]
    assert final["health"] == "ok"


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the injected death
def test_a_dead_estimator_thread_is_restarted_and_after_too_many_deaths_the_process_reports_failed(tmp_path, flight):
    f = flight
    # SystemExit is no Exception: it ends the estimator thread, as a bug in the loop itself would
    payloads = [_frame_bytes(x) for x in f[:6]]
    _, final, listener, statuses, _ = _run(tmp_path, payloads, ZENOH_PORT + 8, MAVLINK_PORT + 8, 0.4,
                                           wrap=lambda odo: FailsOn(odo, [f[2].stamp_ns], SystemExit))
    assert final["frames"]["estimator_restarts"] == 1 and final["health"] == "ok"
    assert [m["time_usec"] for m in listener.of_type("ODOMETRY")][-1] == f[5].stamp_ns // 1000
    cfg = _cfg(ZENOH_PORT + 9, MAVLINK_PORT + 9, "runtime.max_restarts=0")
    process = OnboardProcess(cfg, FailsOn(StereoOdometry(cfg), [f[0].stamp_ns], SystemExit)).start()
    try:
        pub = Publisher(ZENOH_PORT + 9)
        pub.send(_frame_bytes(f[0]))
        assert process.failed.wait(10)
        assert process.status()["health"].startswith("failed: the estimator thread died")
        pub.close()
    finally:
        process.stop()


def test_a_burst_faster_than_compute_is_taken_newest_first_and_the_rest_counted(tmp_path, flight):
    payloads = [_frame_bytes(x) for x in flight[:24]]
    # a generous age limit: this test is about which frame is taken, the next one about stale poses; the estimator at
    # normal priority: the publisher here shares this process at normal priority (a camera driver is its own
    # real-time program), and a real-time estimator would hold the burst back
    _, final, listener, _, _ = _run(tmp_path, payloads, ZENOH_PORT + 2, MAVLINK_PORT + 2, 0.0, "runtime.queue_frames=8",
                                    "mavlink.max_age_ms=60000", "runtime.estimator_priority=null")
    counts = final["frames"]
    assert counts["received"] == 24
    assert counts["processed"] + counts["dropped_queue"] == 24
    stamps = [m["time_usec"] for m in listener.of_type("ODOMETRY")]
    # the first frame (the first keyframe: networks and stereo depth) takes longer than the whole burst, so once it is
    # done the estimator jumps to the newest frame, not to the next in line
    assert stamps[0] == flight[0].stamp_ns // 1000 and stamps[-1] == flight[23].stamp_ns // 1000
    assert len(stamps) <= 3 and counts["dropped_queue"] >= 21


def test_a_pose_older_than_the_limit_is_withheld_and_counted(tmp_path, flight):
    payloads = [_frame_bytes(x) for x in flight[:6]]
    # 1 ms: the first keyframe (networks and stereo depth) is always older than that when it is ready
    _, final, listener, statuses, _ = _run(tmp_path, payloads, ZENOH_PORT + 6, MAVLINK_PORT + 6, 0.12,
                                           "mavlink.max_age_ms=1")
    counts = final["frames"]
    odo = listener.of_type("ODOMETRY")
    assert counts["withheld_stale"] >= 1 and counts["processed"] == 6
    assert len(odo) == 6 - counts["withheld_stale"]
    assert flight[0].stamp_ns // 1000 not in [m["time_usec"] for m in odo]
    assert final["pose_age"]["max_ms"] > 1 and final["pose_age"]["from"] == "arrival"  # replayed stamps
    records = read_flight_log(tmp_path / "onboard.mcap")["/slam/odometry"]
    assert sum(r["withheld_stale"] for r in records) == counts["withheld_stale"]
    assert any(r.startswith("late:") for s in statuses for r in s["degraded"])


def test_an_unposable_frame_is_not_sent_and_a_longer_loss_increments_the_reset_counter(tmp_path, flight):
    f = flight

    def blank(x):
        return encode_frame(FrameMessage(x.stamp_ns, np.zeros_like(x.left), np.zeros_like(x.right)))

    # one black frame (8); then frames 13-18 black: 0.3 s without a pose, longer than odometry.max_untracked_s
    payloads = [_frame_bytes(x) for x in f[:8]] + [blank(f[8])] + [_frame_bytes(x) for x in f[9:13]] \
        + [blank(x) for x in f[13:19]] + [_frame_bytes(x) for x in f[19:24]]
    _, final, listener, _, _ = _run(tmp_path, payloads, ZENOH_PORT + 3, MAVLINK_PORT + 3)
    odo = listener.of_type("ODOMETRY")
    sent = [m["time_usec"] for m in odo]
    # no pose for a frame that could not be posed (nor for the next, re-anchored on the black one: nothing to track)
    assert f[8].stamp_ns // 1000 not in sent and f[10].stamp_ns // 1000 in sent
    assert final["frames"]["untracked"] >= 6 and final["frames"]["processed"] == 24
    lost = [m for m in odo if m["quality"] == -1]
    assert len(lost) == 1 and lost[0]["time_usec"] == f[18].stamp_ns // 1000 and lost[0]["reset_counter"] == 1
    assert np.isnan(lost[0]["pose_covariance"][0])
    resets = [m["reset_counter"] for m in odo]
    assert resets == sorted(resets) and resets[:sent.index(lost[0]["time_usec"])] == [0] * sent.index(lost[0]["time_usec"])
    assert odo[-1]["quality"] > 0
    assert final["reset_counter"] == resets[-1]


def test_the_publisher_can_leave_and_come_back_and_an_absent_autopilot_is_survived(tmp_path, flight):
    cfg = _cfg(ZENOH_PORT + 4, MAVLINK_PORT + 4)  # nobody listens on the MAVLink port
    process = OnboardProcess(cfg, StereoOdometry(cfg), log_path=tmp_path / "onboard.mcap").start()
    try:
        pub = Publisher(ZENOH_PORT + 4)
        for x in flight[:5]:
            pub.send(_frame_bytes(x), 0.12)
        pub.close()
        assert _wait(lambda: process.counts["processed"] == 5)
        time.sleep(cfg.runtime.stale_after_s + 0.3)
        assert process.status()["tracking"].startswith("no frame for")
        pub = Publisher(ZENOH_PORT + 4)
        for x in flight[5:10]:
            pub.send(_frame_bytes(x, encoding="png"), 0.12)
        assert _wait(lambda: process.counts["processed"] == 10)
        assert process.status()["tracking"] == "ok"
        pub.close()
    finally:
        final = process.stop()
    assert final["frames"]["processed"] == 10
    assert final["mavlink"]["sent"] + final["mavlink"]["errors"] == 10
    assert (tmp_path / "onboard.mcap").is_file() and not (tmp_path / "onboard.mcap.partial").exists()


def test_start_up_objects_are_kept_out_of_the_garbage_collectors_scans_while_running():
    import gc

    class NoFrames:  # no frame is sent: the estimator is never asked
        def process(self, frame):
            raise AssertionError("no frame was sent")

        def close(self):
            pass

    cfg = _cfg(ZENOH_PORT + 5, MAVLINK_PORT + 5)
    process = OnboardProcess(cfg, NoFrames()).start()
    try:
        assert gc.get_freeze_count() > 10_000  # modules, config, sessions: not scanned by a full collection
    finally:
        process.stop()
    assert gc.get_freeze_count() == 0
