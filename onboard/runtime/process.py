"""The onboard process: stereo frames in over Zenoh, poses out over MAVLink and Zenoh, a flight log.

Threads, so that receiving never waits for compute:

- Zenoh's callback runs in Zenoh's own receiving thread (not handed to a Python thread: one wake-up
  less per frame; with ``zenoh.realtime_priority`` that thread is SCHED_FIFO, see ``realtime.py``)
  and only appends the raw message to a bounded :class:`FrameQueue`. Newest first: when the
  estimator is free it takes the newest frame and the older ones waiting are dropped and counted
  (``dropped_queue``): the autopilot wants the latest pose, not a backlog.
- The estimator thread decodes (a corrupt message, a frame of the wrong size, checked before its
  images are decoded, or a stamp not after the previous one is skipped and counted, with the reason
  in the status), runs the estimator and sends the pose at once: ODOMETRY over MAVLink (a datagram
  or a serial write; no thread hand-off between the estimate and the autopilot) and the pose on
  Zenoh, both at real-time priority. A pose older than ``mavlink.max_age_ms`` when it is ready is
  not sent to the autopilot (counted in ``withheld_stale``), nor is a frame the estimator could not
  pose (``untracked``). Whatever one frame raises is caught,
  logged (the first of each kind, then every 100th) and counted, and the next frame is processed.
- A watchdog (the status thread) restarts the estimator thread if it ever dies, and counts it;
  after ``runtime.max_restarts`` the status says ``failed`` and :attr:`OnboardProcess.failed` is
  set, so that ``lsg onboard`` exits non-zero for its supervisor to restart it: never a live
  process that has stopped sending poses.
- The recorder thread writes the flight log and sends HEARTBEAT; the status (counters, tracking
  state, latency) goes out at ``runtime.status_hz``.
- With a flight folder and ``store.upload``, the closed submaps are announced and served to the
  ground from a thread of lower priority (``upload.py``); with ``viewer.foxglove`` a Foxglove
  WebSocket shows the image, pose, trajectory, status and map from another (``live_view.py``).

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
from .messages import FrameSizeError, MessageError, PoseMessage, decode_frame, encode_pose, encode_status
from .realtime import RealtimeSection, promote_zenoh_threads, zenoh_thread_policies
from .transport import keys, open_session
from .live_view import LiveView
from .upload import SubmapUploader


class Estimator(Protocol):
    def process(self, frame: StereoFrame) -> OdometryResult: ...

    def close(self) -> None: ...


@dataclass
class Received:
    payload: bytes
    received_ns: int  # wall clock (time.time_ns) when Zenoh handed it over


class FrameQueue:
    """Bounded, thread-safe, newest-first queue of received frames.

    ``get`` hands out the newest frame and drops the older ones waiting (counted in ``dropped``): a frame that
    waited behind a newer one would only give the autopilot an older pose later. When the queue is full, ``put``
    drops the oldest (counted too), so memory stays bounded whatever the sender does.
    """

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
        """The newest frame (None after ``timeout`` s without one); the older ones are dropped."""
        with self._cond:
            if not self._items:
                self._cond.wait(timeout)
            if not self._items:
                return None
            newest = self._items.pop()
            self.dropped += len(self._items)
            self._items.clear()
            return newest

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
    STAMP_CLOCK_TOLERANCE_NS = 5_000_000_000  # stamps this close to the wall clock are taken as on this computer's clock

    def __init__(self, cfg: Config, estimator: Estimator, log_path: Optional[str | Path] = None,
                 session=None, flight_dir: Optional[str | Path] = None) -> None:
        """flight_dir: the estimator's flight folder, whose closed submaps are uploaded (``store.upload``)."""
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
        self.counts = {"received": 0, "processed": 0, **{k: 0 for k in self.SKIP_KINDS}, "withheld_stale": 0,
                       "untracked": 0, "estimator_restarts": 0}
        self.last_reason: dict[str, str] = {}
        self.tracking = "waiting for frames"
        self.reset_counter = 0
        self._latency = collections.deque(maxlen=200)  # receive -> MAVLink sent, s
        self._compute = collections.deque(maxlen=200)  # estimator, s
        self._age = collections.deque(maxlen=200)  # pose age when ready to send (image time -> now), s
        self._age_max_s = 0.0
        self._stamp_clock: Optional[str] = None  # 'stamp' (camera on this clock) or 'arrival', from the first frame
        self.failed = threading.Event()  # the estimator thread died more than runtime.max_restarts times
        self._degraded_now: list[str] = []  # why the system runs degraded, updated by the status thread
        self._degraded_counts = (0, 0, 0)  # (dropped, withheld, processed) at the last update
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
        self.uploader = SubmapUploader(self.session, cfg.zenoh.prefix, flight_dir, cfg.store) \
            if flight_dir is not None and cfg.store.upload else None
        self.view = LiveView(cfg.viewer, flight_dir) if cfg.viewer.foxglove else None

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
        if self.uploader is not None:
            self.uploader.close(self.cfg.store.upload_linger_s)
        if self.view is not None:
            self.view.close()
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
        """Count a skipped frame; log the first of each kind and then every 100th (a flood stays readable)."""
        self.counts[kind] += 1
        self.last_reason[kind] = reason
        n = self.counts[kind]
        if n == 1 or n % 100 == 0:
            log.warning("onboard: skipped a frame (%s, %d so far): %s", kind, n, reason)

    def _frame(self, item: Received) -> Optional[StereoFrame]:
        intr = self.calibration.intrinsics
        try:
            msg = decode_frame(item.payload, expect=(intr.width, intr.height, self.cfg.rig.channels))
        except FrameSizeError as e:
            self._skip("wrong_size", str(e))
            return None
        except MessageError as e:
            self._skip("corrupt", str(e))
            return None
        if self._last_stamp is not None and msg.stamp_ns <= self._last_stamp:
            self._skip("out_of_order", f"frame {msg.stamp_ns} is not after {self._last_stamp}")
            return None
        self._last_stamp = msg.stamp_ns
        frame = StereoFrame(self._index, msg.stamp_ns, msg.left, msg.right, self.calibration)
        self._index += 1
        return frame

    def _estimate_loop(self) -> None:
        with RealtimeSection(self.cfg.runtime.estimator_priority, "the frame-rate estimator"):
            while not self._stop.is_set():
                item = self.queue.get(timeout=0.1)
                if item is not None:
                    self._process(item)

    def _process(self, item: Received) -> None:
        """One frame: decode, estimate, send. Nothing it raises leaves this method: a frame that fails is counted
        (``estimator_error`` with its exception's kind) and the next one is processed."""
        t = FrameTimes(item.received_ns, dequeued_ns=time.time_ns())
        stamp = "?"
        try:
            frame = self._frame(item)
            if frame is None:
                return
            stamp = frame.stamp_ns
            t.decoded_ns = time.time_ns()
            result = self.estimator.process(frame)
            t.estimated_ns = time.time_ns()
            self.counts["processed"] += 1
            if not getattr(result, "posed", True):  # the estimator could not pose this frame: nothing to send
                self.counts["untracked"] += 1
                return
            age_s = (t.estimated_ns - self._image_time_ns(frame.stamp_ns, item.received_ns)) / 1e9
            body = self._publish_pose(result, t, age_s)
        except Exception as e:  # a bug or a bad frame must not take the autopilot's pose stream down
            self._skip("estimator_error", f"frame {stamp}: {type(e).__name__}: {e}")
            return
        self._latency.append((t.sent_ns - t.received_ns) / 1e9)
        self._compute.append((t.estimated_ns - t.decoded_ns) / 1e9)
        self._age.append(age_s)
        self._age_max_s = max(self._age_max_s, age_s)
        self._outbox.put(("pose", t, result, body, age_s))
        if self.view is not None:
            self.view.offer(frame.stamp_ns, frame.left, result.T_world_cam)

    def _image_time_ns(self, stamp_ns: int, received_ns: int) -> int:
        """When the frame's image was taken, on this computer's wall clock: its stamp when the camera stamps on this
        clock (decided on the first frame), else its arrival (a replayed log, a camera on its own clock)."""
        if self._stamp_clock is None:
            self._stamp_clock = "stamp" if abs(received_ns - stamp_ns) < self.STAMP_CLOCK_TOLERANCE_NS else "arrival"
        return stamp_ns if self._stamp_clock == "stamp" else received_ns

    # -- publishing ---------------------------------------------------------------------------
    def _publish_pose(self, r: OdometryResult, t: FrameTimes, age_s: float) -> Optional[BodyOdometry]:
        """ODOMETRY to the autopilot unless the pose is older than ``mavlink.max_age_ms`` (then withheld and counted),
        then the pose on Zenoh (stamps ``t``), at ``zenoh.realtime_priority``; returns what went to MAVLink."""
        lost = r.quality < 0
        self.tracking = "lost" if lost else "ok"
        self.reset_counter = r.reset_counter
        with self._output_priority:
            body = None
            if age_s * 1e3 <= self.cfg.mavlink.max_age_ms:
                body = self.mavlink.send_pose(r.stamp_ns, r.T_world_cam, r.quality, r.reset_counter)
            else:
                self.counts["withheld_stale"] += 1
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

    def _record_pose(self, t: FrameTimes, r: OdometryResult, body: Optional[BodyOdometry], age_s: float) -> None:
        if self.flight_log is not None:
            sent = {} if body is None else {"position_frd": body.position.tolist(), "quaternion_frd":
                                            body.quaternion.tolist(), "velocity_body": body.velocity.tolist()}
            self.flight_log.pose(r.stamp_ns, r.T_world_cam, {
                "stamp_ns": r.stamp_ns, "quality": r.quality, "mavlink_quality": mavlink_quality(r.quality),
                "method": r.method, "keyframe": r.is_keyframe, "inliers": r.inliers, "tracked": r.tracked,
                "reset_counter": r.reset_counter, "withheld_stale": body is None, "age_ms": age_s * 1e3, **sent,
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
            self._watch_estimator()
            self._update_degraded()
            status = self.status()
            self._outbox.put(("status", status))
            if self.view is not None:
                self.view.offer_status(status)

    def _watch_estimator(self) -> None:
        """Restart the estimator thread if it died (counted); past ``runtime.max_restarts`` set :attr:`failed`."""
        thread = self._threads["estimator"]
        if thread.is_alive() or self._stop.is_set() or self.failed.is_set():
            return
        if self.counts["estimator_restarts"] >= self.cfg.runtime.max_restarts:
            log.error("onboard: the estimator thread died again after %d restarts: giving up (exit for the "
                      "supervisor to restart the process)", self.counts["estimator_restarts"])
            self.failed.set()
            return
        self.counts["estimator_restarts"] += 1
        log.error("onboard: the estimator thread died; restarting it (%d of at most %d)",
                  self.counts["estimator_restarts"], self.cfg.runtime.max_restarts)
        self._threads["estimator"] = threading.Thread(target=self._estimate_loop, name="onboard-estimator", daemon=True)
        self._threads["estimator"].start()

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
        alive = self._threads.get("estimator") is not None and self._threads["estimator"].is_alive()
        if self.failed.is_set():
            health = f"failed: the estimator thread died {self.counts['estimator_restarts'] + 1} times"
        elif not alive and self._threads and not self._stop.is_set():
            health = "failed: the estimator thread is not running (restarting)"
        else:
            health = "ok"
        ages = list(self._age)
        return {
            "tracking": tracking,
            "health": health,
            "degraded": list(self._degraded_now),
            "frames": {**self.counts, "dropped_queue": self.queue.dropped, "queued": len(self.queue)},
            "skip_reasons": dict(self.last_reason),
            "reset_counter": self.reset_counter,
            "latency_receive_to_mavlink": _percentiles(list(self._latency)),
            "latency_estimator": _percentiles(list(self._compute)),
            "pose_age": {**_percentiles(ages), "max_ms": round(self._age_max_s * 1e3, 2),
                         "from": self._stamp_clock or "unknown"},
            "mapping": getattr(self.estimator, "mapping_status", lambda: None)(),
            "upload": None if self.uploader is None else self.uploader.status(),
            "zenoh_threads": zenoh_thread_policies(),
            "mavlink": {"connection": self.cfg.mavlink.connection, "sent": self.mavlink.sent,
                        "errors": self.mavlink.errors, "last_error": self.mavlink.last_error,
                        "autopilot_seen": self.mavlink.link is not None and self.mavlink.link.heartbeat is not None,
                        "local_frame": self.mavlink.frd.alignment},
        }

    def _update_degraded(self) -> None:
        """Why the system runs degraded now (empty: it does not): the estimator's reasons (e.g. keyframe work cut
        back) and the frame path's (frames dropped or poses withheld since the last update); logged when the state
        changes (the status and the flight log carry it)."""
        reasons = list(getattr(self.estimator, "degraded", lambda: [])())
        now = (self.queue.dropped, self.counts["withheld_stale"], self.counts["processed"])
        dropped, withheld, processed = (a - b for a, b in zip(now, self._degraded_counts))
        self._degraded_counts = now
        if dropped:
            reasons.append(f"behind: {dropped} frames dropped, {processed} processed since the last status")
        if withheld:
            reasons.append(f"late: {withheld} poses withheld as older than {self.cfg.mavlink.max_age_ms:g} ms")
        kinds = [r.split(":")[0] for r in reasons]
        if kinds != [r.split(":")[0] for r in self._degraded_now]:
            log.warning("onboard: %s", "running degraded: " + "; ".join(reasons) if reasons else "no longer degraded")
        self._degraded_now = reasons
