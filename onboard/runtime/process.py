"""The onboard process: stereo frames in over Zenoh, poses out over MAVLink and Zenoh, a flight log.

Threads, so that receiving never waits for compute:

- Zenoh's callback runs in Zenoh's own receiving thread (not handed to a Python thread: one wake-up
  less per frame; with ``zenoh.realtime_priority`` that thread is SCHED_FIFO, see ``realtime.py``)
  and only appends the raw message to a bounded :class:`FrameQueue`. Drop policy:
  keep the newest; when the queue is full the oldest waiting frame is dropped and counted
  (``dropped_queue``): the autopilot wants the latest pose, not a backlog.
- The estimator thread decodes (a corrupt message, a frame of the wrong size or a stamp not after
  the previous one is skipped and counted, with the reason in the status), runs the estimator and
  sends the pose at once: ODOMETRY over MAVLink (a datagram or a serial write; no thread hand-off
  between the estimate and the autopilot) and the pose on Zenoh, both at real-time priority.
- The recorder thread writes the flight log and sends HEARTBEAT; the status (counters, tracking
  state, latency) goes out at ``runtime.status_hz``.

``stop()`` (SIGINT / SIGTERM in ``lsg onboard``) finishes the frame in work, closes the log and
the connections. Nothing a peer sends or fails to send stops the process.
"""

from __future__ import annotations

import collections
import gc
import queue
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Protocol

import numpy as np
import zenoh

from ..config import Config
from ..frontend.odometry import OdometryResult
from ..io.errors import log
from ..io.frames import StereoFrame
from .flight_log import FlightLog
from .mavlink_out import BodyOdometry, MavlinkSender, mavlink_quality
from .messages import MessageError, PoseMessage, decode_frame, encode_pose, encode_status
from .realtime import RealtimeSection, promote_zenoh_threads, zenoh_thread_policies
from .transport import keys, open_session


class Estimator(Protocol):
    def process(self, frame: StereoFrame) -> OdometryResult: ...

    def close(self) -> None: ...


@dataclass
class Received:
    payload: bytes
    received_ns: int  # wall clock (time.time_ns) when Zenoh handed it over


class FrameQueue:
    """Bounded, thread-safe, keep-newest queue of received frames."""

    def __init__(self, capacity: int) -> None:
        self._items: collections.deque[Received] = collections.deque()
        self._capacity = capacity
        self._cond = threading.Condition()
        self.dropped = 0

    def put(self, item: Received) -> None:
        with self._cond:
            if len(self._items) >= self._capacity:
                self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self._cond.notify()

    def get(self, timeout: float) -> Optional[Received]:
        with self._cond:
            if not self._items:
                self._cond.wait(timeout)
            return self._items.popleft() if self._items else None

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


@dataclass
class FrameTimes:
    """When each stage of one frame ended (wall clock, time.time_ns): Zenoh handed it over, the estimator thread
    took it from the queue, decoded and checked it, estimated its pose, sent ODOMETRY, put the pose on Zenoh."""

    received_ns: int
    dequeued_ns: int
    decoded_ns: int = 0
    estimated_ns: int = 0
    sent_ns: int = 0
    put_ns: int = 0


def _percentiles(values) -> dict:
    if not values:
        return {"p50_ms": None, "p99_ms": None}
    ms = np.asarray(values) * 1e3
    return {"p50_ms": round(float(np.percentile(ms, 50)), 2), "p99_ms": round(float(np.percentile(ms, 99)), 2)}


class OnboardProcess:
    """Runs an estimator on the frames of ``<prefix>/camera/stereo``; see the module docstring."""

    SKIP_KINDS = ("corrupt", "wrong_size", "out_of_order", "estimator_error")

    def __init__(self, cfg: Config, estimator: Estimator, log_path: Optional[str | Path] = None,
                 session=None) -> None:
        self.cfg = cfg
        self.estimator = estimator
        self.calibration = cfg.rig.calibration
        self.queue = FrameQueue(cfg.runtime.queue_frames)
        self.mavlink = MavlinkSender(cfg.mavlink, cfg.rig.T_body_cam_matrix)
        # the estimator thread sends the pose at real-time priority: at normal priority, a thread that an RT thread
        # (Zenoh's, the receiver's) preempted there could wait a scheduler tick behind the compute threads
        self._output_priority = RealtimeSection(cfg.zenoh.realtime_priority, "the pose output")
        self._own_session = session is None
        self.session = session or open_session(cfg.zenoh)
        self.keys = keys(cfg.zenoh.prefix)
        self.flight_log = FlightLog(log_path, {"config": str(cfg.source)}) if log_path else None
        self.counts = {"received": 0, "processed": 0, **{k: 0 for k in self.SKIP_KINDS}}
        self.last_reason: dict[str, str] = {}
        self.tracking = "waiting for frames"
        self.reset_counter = 0
        self._latency = collections.deque(maxlen=200)  # receive -> MAVLink sent, s
        self._compute = collections.deque(maxlen=200)  # estimator, s
        self._last_receive = 0.0
        self._last_stamp: Optional[int] = None
        self._index = 0
        self._outbox: queue.Queue = queue.Queue()
        self._stop = threading.Event()  # estimator and status threads
        self._drain = threading.Event()  # recorder: set once the estimator has stopped
        self._threads: dict[str, threading.Thread] = {}
        self._subscriber = None
        self._pose_pub = self.session.declare_publisher(self.keys["pose"])
        self._status_pub = self.session.declare_publisher(self.keys["status"])

    # -- life cycle ---------------------------------------------------------------------------
    def start(self) -> "OnboardProcess":
        # A thread that wants the GIL waits up to this long for it: Python's default (5 ms) shows up in the
        # receive and publish latency whenever the estimator thread is busy in Python code.
        sys.setswitchinterval(self.cfg.runtime.gil_switch_interval_ms / 1e3)
        # Everything loaded so far (modules, models, config: ~10^5 objects) lives as long as the process: moved
        # out of the garbage collector's reach, so that a full collection, which holds the GIL, does not scan
        # it again (~30 ms each time otherwise) while a frame or a pose waits.
        gc.collect()
        gc.freeze()
        # indirect=False: the callback runs in Zenoh's receiving thread (zenoh-python's default hands each sample to
        # a Python thread of normal priority, one more wake-up that waits behind the estimator for a core).
        self._subscriber = self.session.declare_subscriber(
            self.keys["stereo"], zenoh.handlers.Callback(self._on_frame, indirect=False))
        for target, name in ((self._estimate_loop, "estimator"), (self._record_loop, "recorder"),
                             (self._status_loop, "status")):
            self._threads[name] = threading.Thread(target=target, name=f"onboard-{name}", daemon=True)
            self._threads[name].start()
        return self

    def stop(self, timeout: float = 10.0) -> dict:
        """Stop receiving, finish the work in hand, close log and connections; returns the final status."""
        if self._subscriber is not None:
            self._subscriber.undeclare()
            self._subscriber = None
        self._stop.set()
        for name in ("estimator", "status"):
            self._threads[name].join(timeout)
        self.estimator.close()
        self._drain.set()
        self._threads["recorder"].join(timeout)
        final = self.status()
        self._write_status(final)
        if self.flight_log is not None:
            self.flight_log.close()
        self.mavlink.close()
        self._pose_pub.undeclare()
        self._status_pub.undeclare()
        if self._own_session:
            self.session.close()
        gc.unfreeze()
        return final

    # -- receiving ----------------------------------------------------------------------------
    def _on_frame(self, sample) -> None:
        """Zenoh's thread: hand the bytes over and return at once."""
        self.counts["received"] += 1
        self._last_receive = time.monotonic()
        self.queue.put(Received(sample.payload.to_bytes(), time.time_ns()))

    def _skip(self, kind: str, reason: str) -> None:
        self.counts[kind] += 1
        self.last_reason[kind] = reason
        log.warning("onboard: skipped a frame (%s): %s", kind, reason)

    def _frame(self, item: Received) -> Optional[StereoFrame]:
        try:
            msg = decode_frame(item.payload)
        except MessageError as e:
            self._skip("corrupt", str(e))
            return None
        intr = self.calibration.intrinsics
        if msg.left.shape[:2] != (intr.height, intr.width) or (msg.left.ndim == 3) != (self.cfg.rig.channels == 3):
            self._skip("wrong_size", f"frame {msg.stamp_ns}: {msg.left.shape}, the rig is "
                                     f"{intr.width}x{intr.height}x{self.cfg.rig.channels}")
            return None
        if self._last_stamp is not None and msg.stamp_ns <= self._last_stamp:
            self._skip("out_of_order", f"frame {msg.stamp_ns} is not after {self._last_stamp}")
            return None
        self._last_stamp = msg.stamp_ns
        frame = StereoFrame(self._index, msg.stamp_ns, msg.left, msg.right, self.calibration)
        self._index += 1
        return frame

    def _estimate_loop(self) -> None:
        while not self._stop.is_set():
            item = self.queue.get(timeout=0.1)
            if item is None:
                continue
            t = FrameTimes(item.received_ns, dequeued_ns=time.time_ns())
            frame = self._frame(item)
            if frame is None:
                continue
            t.decoded_ns = time.time_ns()
            try:
                result = self.estimator.process(frame)
            except Exception as e:  # an estimator bug must not take the autopilot's pose stream down
                self._skip("estimator_error", f"frame {frame.stamp_ns}: {type(e).__name__}: {e}")
                continue
            t.estimated_ns = time.time_ns()
            self.counts["processed"] += 1
            body = self._publish_pose(result, t)
            self._latency.append((t.sent_ns - t.received_ns) / 1e9)
            self._compute.append((t.estimated_ns - t.decoded_ns) / 1e9)
            self._outbox.put(("pose", t, result, body))

    # -- publishing ---------------------------------------------------------------------------
    def _publish_pose(self, r: OdometryResult, t: FrameTimes) -> BodyOdometry:
        """ODOMETRY to the autopilot, then the pose on Zenoh (stamps ``t``), at ``zenoh.realtime_priority``; returns
        what went to MAVLink."""
        lost = r.quality < 0
        self.tracking = "lost" if lost else "ok"
        self.reset_counter = r.reset_counter
        with self._output_priority:
            body = self.mavlink.send_pose(r.stamp_ns, r.T_world_cam, r.quality, r.reset_counter)
            t.sent_ns = time.time_ns()
            self._pose_pub.put(encode_pose(PoseMessage(r.stamp_ns, r.T_world_cam, max(r.quality, 0.0),
                                                       r.reset_counter, "lost" if lost else "ok")))
            t.put_ns = time.time_ns()
        return body

    def _record_loop(self) -> None:
        while not (self._drain.is_set() and self._outbox.empty()):
            try:
                kind, *payload = self._outbox.get(timeout=0.1)
            except queue.Empty:
                self.mavlink.heartbeat()
                continue
            if kind == "status":
                self._write_status(payload[0])
            else:
                self._record_pose(*payload)
            self.mavlink.heartbeat()

    def _record_pose(self, t: FrameTimes, r: OdometryResult, body: BodyOdometry) -> None:
        if self.flight_log is not None:
            self.flight_log.pose(r.stamp_ns, r.T_world_cam, {
                "stamp_ns": r.stamp_ns, "quality": r.quality, "mavlink_quality": mavlink_quality(r.quality),
                "method": r.method, "keyframe": r.is_keyframe, "inliers": r.inliers, "tracked": r.tracked,
                "reset_counter": r.reset_counter, "position_frd": body.position.tolist(),
                "quaternion_frd": body.quaternion.tolist(), "velocity_body": body.velocity.tolist(),
                "received_ns": t.received_ns, "queue_ms": (t.dequeued_ns - t.received_ns) / 1e6,
                "decode_ms": (t.decoded_ns - t.dequeued_ns) / 1e6, "compute_ms": (t.estimated_ns - t.decoded_ns) / 1e6,
                "send_ms": (t.sent_ns - t.estimated_ns) / 1e6, "sent_ns": t.sent_ns,
                "pose_put_ms": (t.put_ns - t.sent_ns) / 1e6, "latency_ms": (t.sent_ns - t.received_ns) / 1e6,
            })

    def _status_loop(self) -> None:
        period = 1.0 / self.cfg.runtime.status_hz
        priority = self.cfg.zenoh.realtime_priority
        refused = None  # open_session warned already if it was
        while not self._stop.wait(period):
            if priority is not None and refused is None:
                refused = promote_zenoh_threads(priority)  # Zenoh adds threads as it goes, some from normal ones
            self._outbox.put(("status", self.status()))

    def _write_status(self, status: dict) -> None:
        self._status_pub.put(encode_status(status))
        if self.flight_log is not None:
            self.flight_log.status(time.time_ns(), status)

    def status(self) -> dict:
        """Counters, tracking state and latency figures (what goes out on ``<prefix>/slam/status``)."""
        waiting = self._last_receive == 0 or time.monotonic() - self._last_receive > self.cfg.runtime.stale_after_s
        tracking = self.tracking
        if waiting:
            tracking = "waiting for frames" if self._last_receive == 0 else (
                f"no frame for {time.monotonic() - self._last_receive:.1f} s (last state: {self.tracking})")
        return {
            "tracking": tracking,
            "frames": {**self.counts, "dropped_queue": self.queue.dropped, "queued": len(self.queue)},
            "skip_reasons": dict(self.last_reason),
            "reset_counter": self.reset_counter,
            "latency_receive_to_mavlink": _percentiles(list(self._latency)),
            "latency_estimator": _percentiles(list(self._compute)),
            "zenoh_threads": zenoh_thread_policies(),
            "mavlink": {"connection": self.cfg.mavlink.connection, "sent": self.mavlink.sent,
                        "errors": self.mavlink.errors, "last_error": self.mavlink.last_error},
        }
