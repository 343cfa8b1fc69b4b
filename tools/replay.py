"""Replay a recorded flight (MCAP log, KITTI or EuRoC folder) as stereo frames on Zenoh.

``rate`` 1.0 keeps the recording's timing, 2.0 plays twice as fast, 0 publishes as fast as Zenoh
accepts (the publisher blocks under congestion rather than dropping, so a slow subscriber on a
reliable link paces it). In real time each frame is read from the log shortly before it is due, away
from the send of the frame before it; waiting for its time and the put run at the session's
``realtime_priority`` (SCHED_FIFO, as a camera driver would: a put that waits for a core behind
the subscriber's compute is late by a scheduler tick), reading and encoding at normal priority. As
fast as possible, everything runs at normal priority.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Optional

import zenoh

from onboard.config import ZenohConfig
from onboard.io.sequences import open_sequence
from onboard.runtime.messages import FrameMessage, encode_frame
from onboard.runtime.realtime import RealtimeSection
from onboard.runtime.transport import keys, open_session
from onboard.errors import InputError


READ_MARGIN_S = 0.003  # in real time the next frame is read twice its usual read time plus this before it can be due


def _sleep_until(t: float) -> None:
    """Sleep until ``time.perf_counter()`` reaches ``t`` (no sleep if it has)."""
    wait = t - time.perf_counter()
    if wait > 0:
        time.sleep(wait)


def replay(src: str | Path, zcfg: ZenohConfig, rate: float = 1.0, encoding: str = "raw",
           session: Optional[zenoh.Session] = None,
           progress: Optional[Callable[[int, int], None]] = None, wait_for_subscriber_s: float = 0.0) -> dict:
    """Publish every frame of ``src`` on ``<prefix>/camera/stereo``; returns counts, timing and, per frame,
    ``published``: (stamp_ns, wall-clock ns just before the put).

    wait_for_subscriber_s: wait up to this long for a subscriber to match before the first frame
    (a frame published before the route is up is lost); ValueError if none appears.
    """
    if rate < 0:
        raise InputError(f"rate must be >= 0, got {rate}")
    seq = open_sequence(src)
    own = session is None
    session = session or open_session(zcfg)
    pub = session.declare_publisher(keys(zcfg.prefix)["stereo"], congestion_control=zenoh.CongestionControl.BLOCK)
    try:
        deadline = time.monotonic() + wait_for_subscriber_s
        while wait_for_subscriber_s > 0 and not pub.matching_status.matching:
            if time.monotonic() > deadline:
                raise InputError(f"no subscriber on {keys(zcfg.prefix)['stereo']} after {wait_for_subscriber_s} s "
                                 f"(connect {zcfg.connect}, listen {zcfg.listen})")
            time.sleep(0.01)
        sent, published, seconds = _publish(seq, pub, rate, encoding, progress,
                                            RealtimeSection(zcfg.realtime_priority if rate > 0 else None,
                                                            "the publishing loop"))
    finally:
        pub.undeclare()
        if own:
            session.close()
    return {"sent": sent, "skipped": seq.skipped.count, "seconds": seconds, "published": published}


def _publish(seq, pub, rate: float, encoding: str, progress,
             realtime: RealtimeSection) -> tuple[int, list[tuple[int, int]], float]:
    """The publishing loop of :func:`replay`: each frame is read and encoded at normal priority, then waited for and
    put inside ``realtime`` (decoding or encoding images is not what a camera driver does at its priority: a
    real-time thread doing it would keep the subscriber's estimator off its core). Returns (frames sent,
    published, seconds)."""
    sent, t_log0, last_stamp, interval = 0, None, None, float("inf")
    published: list[tuple[int, int]] = []
    frames = iter(seq)
    read_s, read_at = 0.0, None  # how long reading a frame takes (running mean); when to read the next
    t_wall0 = time.perf_counter()
    while True:
        if read_at is not None:
            _sleep_until(read_at)
        t_read = time.perf_counter()
        frame = next(frames, None)
        if frame is None:
            break
        due = None
        if rate > 0:
            took = time.perf_counter() - t_read
            read_s = took if sent == 0 else 0.9 * read_s + 0.1 * took
            t_log0 = frame.stamp_ns if t_log0 is None else t_log0
            due = t_wall0 + (frame.stamp_ns - t_log0) / 1e9 / rate
            # Read the next frame just before it can be due (the shortest interval so far: after a gap in the
            # log it is not read late), not right after this put: reading then (decoding images, parsing the
            # log) competes with sending this frame and shows in its latency (2-core machine, 10 Hz 640x480:
            # p99 6-7 ms instead of 2 ms at the receiver).
            if last_stamp is not None and frame.stamp_ns > last_stamp:
                interval = min(interval, (frame.stamp_ns - last_stamp) / 1e9 / rate)
            read_at = due + interval - 2 * read_s - READ_MARGIN_S if interval < float("inf") else None
            last_stamp = frame.stamp_ns
        payload = encode_frame(FrameMessage(frame.stamp_ns, frame.left, frame.right), encoding)
        with realtime:
            if due is not None:
                _sleep_until(due)
            published.append((frame.stamp_ns, time.time_ns()))
            pub.put(payload)
        sent += 1
        if progress is not None:
            progress(sent, len(seq))
    return sent, published, time.perf_counter() - t_wall0
