"""Onboard runtime: end-to-end latency and the cost of the transport (2 cores, loopback).

1. End to end: the simulated drone flight (640x480 gray, 20 Hz) replayed in real time over Zenoh
   into the onboard process (real odometry) and out over MAVLink/UDP to a pymavlink receiver.
   Per frame: published -> received by the onboard process -> dequeued -> estimate done ->
   ODOMETRY received; p50 / p99 of each stage and of the transport alone (total - estimator).
2. The transport alone: 10 Hz 640x480 frames from a separate publisher process into the onboard
   process with a pass-through estimator (identity pose, no compute), CPU time of this process.

    python -m tools.bench.runtime [--frames N]
"""
from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from onboard.config import ZenohConfig, load_config
from onboard.frontend.odometry import OdometryResult, StereoOdometry
from onboard.io.mcap_log import McapLogReader
from onboard.runtime.messages import FrameMessage, encode_frame
from onboard.runtime.transport import keys, open_session
from onboard.runtime.flight_log import read_flight_log
from onboard.runtime.process import OnboardProcess
from tools.mavlink_listener import MavlinkListener
from tools.replay import replay
from tools.sim.simulator import record_simulation

REPO = Path(__file__).resolve().parents[2]
ENDPOINT, MAVLINK = "tcp/127.0.0.1:17490", 14690


class PassThrough:
    """Identity pose for every frame: isolates the transport's own cost (benchmark only)."""

    def process(self, frame) -> OdometryResult:
        return OdometryResult(frame.index, frame.stamp_ns, np.eye(4), 1.0, "klt", False, 0, 0, 0, 0.0)

    def close(self) -> None:
        pass


def _percentiles(ms) -> str:
    ms = np.asarray(ms)
    return f"{np.percentile(ms, 50):.2f} | {np.percentile(ms, 99):.2f}"


def _publish_encoded(payloads: list[tuple[int, bytes]], rate_hz: float) -> list[tuple[int, int]]:
    """Publish pre-encoded frames at ``rate_hz`` (no reading or encoding on the way): (stamp, wall ns) sent."""
    session = open_session(ZenohConfig(connect=[ENDPOINT]))
    pub = session.declare_publisher(keys("drone")["stereo"])
    while not pub.matching_status.matching:
        time.sleep(0.01)
    sent, t0 = [], time.perf_counter()
    for i, (stamp, payload) in enumerate(payloads):
        time.sleep(max(0.0, t0 + i / rate_hz - time.perf_counter()))
        sent.append((stamp, time.time_ns()))
        pub.put(payload)
    pub.undeclare()
    session.close()
    return sent


def _run(cfg, estimator, log: Path, flight: Path, rate: float, publisher: str):
    """publisher: 'replay' (lsg replay's code in this process), 'external' (lsg replay, another process) or
    'encoded' (pre-encoded frames from this process, at the rig's rate)."""
    listener = MavlinkListener(f"udpin:127.0.0.1:{MAVLINK}").start()
    process = OnboardProcess(cfg, estimator, log_path=log).start()
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    t0 = time.perf_counter()
    published = []
    try:
        if publisher == "external":
            subprocess.run([sys.executable, "-m", "tools.cli", "replay", str(flight), "--rate", str(rate),
                            "--connect", ENDPOINT], check=True, capture_output=True)
        elif publisher == "encoded":
            payloads = [(f.stamp_ns, encode_frame(FrameMessage(f.stamp_ns, f.left, f.right)))
                        for f in McapLogReader(flight)]
            published = _publish_encoded(payloads, cfg.rig.rate_hz)
        else:
            published = replay(flight, ZenohConfig(connect=[ENDPOINT]), rate=rate, wait_for_subscriber_s=10)["published"]
        time.sleep(1.0)
    finally:
        wall = time.perf_counter() - t0
        cpu1 = resource.getrusage(resource.RUSAGE_SELF)
        final = process.stop()
        listener.stop()
    cpu = (cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)
    return final, listener, published, cpu, wall


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=400)
    p.add_argument("overrides", nargs="*", metavar="key.sub=value", help="config overrides of the end-to-end run")
    a = p.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="lsg-bench-runtime-"))
    over = [f"sim.trajectory.num_frames={a.frames}", f"zenoh.listen=['{ENDPOINT}']",
            f"mavlink.connection=udpout:127.0.0.1:{MAVLINK}"]
    cfg = load_config(REPO / "configs" / "sim_indoor.yaml", [*over, *a.overrides])
    flight = tmp / "flight.mcap"
    record_simulation(cfg, flight)

    final, listener, published, _, _ = _run(cfg, StereoOdometry(cfg), tmp / "e2e.mcap", flight, 1.0, "replay")
    records = {r["stamp_ns"] // 1000: r for r in read_flight_log(tmp / "e2e.mcap")["/slam/odometry"]}
    sent = {s // 1000: w for s, w in published}
    rows = []
    for m in listener.of_type("ODOMETRY"):
        r = records.get(m["time_usec"])
        if r is None or m["time_usec"] not in sent:
            continue
        pub = sent[m["time_usec"]]
        rows.append(((r["received_ns"] - pub) / 1e6, r["queue_ms"], r["compute_ms"],
                     (m["received_ns"] - r["sent_ns"]) / 1e6 + (r["sent_ns"] - r["received_ns"]) / 1e6
                     - r["queue_ms"] - r["compute_ms"], (m["received_ns"] - pub) / 1e6))
    rows = np.array(rows)
    total, compute = rows[:, 4], rows[:, 2]
    print(f"end to end, {len(rows)} of {a.frames} frames with a pose (dropped {final['frames']['dropped_queue']}), "
          f"20 Hz 640x480 gray, real odometry\n")
    print("| stage | p50 ms | p99 ms |")
    print("|---|---|---|")
    print(f"| Zenoh: published -> received by the onboard process | {_percentiles(rows[:, 0])} |")
    print(f"| input queue wait | {_percentiles(rows[:, 1])} |")
    print(f"| estimator (stereo odometry) | {_percentiles(compute)} |")
    print(f"| decode + publish + MAVLink/UDP to the receiver | {_percentiles(rows[:, 3])} |")
    print(f"| total: published -> ODOMETRY received | {_percentiles(total)} |")
    print(f"| transport added (total - estimator - queue wait) | {_percentiles(total - compute - rows[:, 1])} |")

    cfg10 = load_config(REPO / "configs" / "sim_indoor.yaml", [*over, "rig.rate_hz=10", "sim.trajectory.num_frames=100"])
    flight10 = tmp / "flight10.mcap"
    record_simulation(cfg10, flight10, with_depth=False)
    _, listener, published, _, _ = _run(cfg10, PassThrough(), tmp / "passthrough.mcap", flight10, 1.0, "encoded")
    sent = {s // 1000: w for s, w in published}
    alone = [(m["received_ns"] - sent[m["time_usec"]]) / 1e6 for m in listener.of_type("ODOMETRY")
             if m["time_usec"] in sent]
    print(f"\ntransport alone (pass-through estimator, 10 Hz, pre-encoded frames): published -> ODOMETRY "
          f"received p50 | p99 = {_percentiles(alone)} ms over {len(alone)} frames")
    final, listener, _, cpu, wall = _run(cfg10, PassThrough(), tmp / "transport.mcap", flight10, 1.0, "external")
    print(f"transport alone: {final['frames']['processed']} frames of 640x480 gray stereo at 10 Hz from another "
          f"process, pass-through estimator, {len(listener.of_type('ODOMETRY'))} ODOMETRY received")
    print(f"CPU of the onboard side: {100 * cpu / wall:.1f} % of one core ({cpu:.2f} s over {wall:.1f} s)")


if __name__ == "__main__":
    main()
