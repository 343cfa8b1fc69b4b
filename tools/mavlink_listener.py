"""A small MAVLink receiver standing in for the autopilot: records every ODOMETRY,
VISION_POSITION_ESTIMATE and HEARTBEAT it gets, with the wall-clock time of arrival.

On a drone the autopilot has its own processor. Here it shares the companion computer's cores with
the estimator, so for latency measurements its receiving thread can run at real-time priority
(``realtime_priority``), so that what it records is when the message arrived, not when a core was free."""
from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from onboard.runtime.realtime import RealtimeSection  # noqa: E402

RECORDED = ("ODOMETRY", "VISION_POSITION_ESTIMATE", "HEARTBEAT")


class MavlinkListener:
    """Receives on ``connection`` (e.g. ``udpin:127.0.0.1:14540``) in a thread until ``stop()``; that thread at
    SCHED_FIFO ``realtime_priority`` if given (and permitted)."""

    def __init__(self, connection: str, realtime_priority: int | None = None) -> None:
        self.connection = mavutil.mavlink_connection(connection, dialect="common")
        self.messages: list[dict] = []
        self.bad = 0  # messages that failed MAVLink's checksum / parsing
        self.realtime_priority = realtime_priority
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mavlink-listener", daemon=True)

    def start(self) -> "MavlinkListener":
        self._thread.start()
        return self

    def _run(self) -> None:
        with RealtimeSection(self.realtime_priority, "the MAVLink receiver"):
            self._receive()

    def _receive(self) -> None:
        while not self._stop.is_set():
            msg = self.connection.recv_match(blocking=True, timeout=0.1)
            if msg is None:
                continue
            kind = msg.get_type()
            if kind == "BAD_DATA":
                self.bad += 1
            elif kind in RECORDED:
                record = msg.to_dict()
                record["received_ns"] = time.time_ns()
                record["source"] = [msg.get_srcSystem(), msg.get_srcComponent()]
                record["mavlink_version"] = 2 if msg.get_msgbuf()[0] == 0xFD else 1  # the frame's start byte
                self.messages.append(record)

    def of_type(self, kind: str) -> list[dict]:
        return [m for m in self.messages if m["mavpackettype"] == kind]

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.connection.close()

    def save(self, path: str | Path) -> None:
        with open(path, "w") as f:
            for m in self.messages:
                f.write(json.dumps(m, default=float) + "\n")


def main(argv: list[str] | None = None) -> None:
    """``python -m tools.mavlink_listener udpin:127.0.0.1:14540 --out received.jsonl``: receive until SIGINT or
    SIGTERM, then write every recorded message as a JSON line (prints ``listening`` once the port is bound)."""
    import argparse
    import signal

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("connection", help="pymavlink connection string, e.g. udpin:127.0.0.1:14540")
    p.add_argument("--out", required=True, help="JSON-lines file of the received messages")
    p.add_argument("--realtime-priority", type=int, metavar="N",
                   help="receive at SCHED_FIFO priority N (latency measurements on a shared computer; 0: normal)")
    a = p.parse_args(argv)
    listener = MavlinkListener(a.connection, a.realtime_priority or None).start()
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    print("listening", flush=True)
    done.wait()
    listener.stop()
    listener.save(a.out)
    print(f"{len(listener.messages)} messages ({listener.bad} bad) -> {a.out}", flush=True)


if __name__ == "__main__":
    main()
