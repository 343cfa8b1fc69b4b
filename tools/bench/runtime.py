"""Onboard runtime: end-to-end latency and the cost of the transport (2 cores, loopback).

Deployed, the camera driver, the onboard process and the autopilot are separate programs; so here:
the publisher is ``lsg replay`` (a child process, real time), the autopilot a MAVLink receiver
(``python -m tools.mavlink_listener``, a child process), and this process runs only the onboard
process (so that its CPU use is measured alone).

1. End to end: the simulated drone flight (640x480 gray, 20 Hz) with the real odometry. Per frame:
   published -> received by the onboard process -> dequeued -> decoded -> estimate done -> ODOMETRY
   sent -> ODOMETRY received; p50 / p99 of each stage and of the transport alone (total - estimator -
   queue wait), over the frames after the first 5 (the route warming up; their worst total is
   printed apart). The three programs run as deployed: Zenoh's threads, the publisher's put and the
   pose output at ``zenoh.realtime_priority``; the autopilot stand-in receives at that priority too
   (a real autopilot has its own processor). The receiver may stamp a message before the sender's clock
   read after the send returns, so "sent" and "to the receiver" split a frame's time loosely; their
   sum is exact.
2. The transport alone: 600 frames at 10 Hz, 640x480 with a pass-through estimator (identity pose, no
   compute): latency, and the CPU time of the onboard side.

With ``viewer.foxglove=true`` the onboard process serves the live view and a Foxglove client in its own process
(``tools.bench.foxglove_client``, standing for the ground station) subscribes to every topic for the whole run;
``--view-ab N`` runs the end-to-end flight N times each with the view off and on, interleaved, and prints the
differences.

    python -m tools.bench.runtime [--frames N] [key.sub=value ...]
    python -m tools.bench.runtime --view-ab 6      # the live view off / on, 6 interleaved pairs
"""
from __future__ import annotations

import argparse
import json
import resource
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from onboard.config import load_config
from onboard.frontend.odometry import OdometryResult, StereoOdometry
from onboard.runtime.flight_log import read_flight_log
from onboard.runtime.process import OnboardProcess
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


def _child(cmd: list[str], ready: str | None = None) -> subprocess.Popen:
    """Start ``python -m ...`` as a child; with ``ready``, wait until it prints that line."""
    proc = subprocess.Popen([sys.executable, "-m", *cmd], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    while ready is not None:
        line = proc.stdout.readline()
        if not line:
            raise RuntimeError(f"{' '.join(cmd)} exited before it was ready")
        if line.strip() == ready:
            break
    return proc


def scheduler_stalls(seconds: float = 10.0) -> np.ndarray:
    """How late this machine wakes a thread: overshoot (ms) of each 1 ms sleep over ``seconds``, idle. On a
    shared virtual machine the tail of this (the VM descheduled) bounds every latency tail measured here."""
    late, end = [], time.perf_counter() + seconds
    while time.perf_counter() < end:
        t = time.perf_counter()
        time.sleep(0.001)
        late.append((time.perf_counter() - t - 0.001) * 1e3)
    return np.asarray(late)


def _jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def _run(cfg, estimator, tmp: Path, name: str, flight: Path):
    """Onboard process in this process; ``lsg replay``, the MAVLink receiver and (view on) a Foxglove client as child
    processes.
    Returns (final status, flight-log path, ODOMETRY messages received, {stamp_ns: published ns}, CPU s, wall s)."""
    received, published, log = tmp / f"{name}-mavlink.jsonl", tmp / f"{name}-published.jsonl", tmp / f"{name}.mcap"
    priority = str(cfg.zenoh.realtime_priority or 0)  # the three programs alike; 0: normal scheduling
    listener = _child(["tools.mavlink_listener", f"udpin:127.0.0.1:{MAVLINK}", "--out", str(received),
                       "--realtime-priority", priority], "listening")
    process = OnboardProcess(cfg, estimator, log_path=log).start()
    viewer = None if process.view is None else _child(["tools.bench.foxglove_client", str(process.view.port)],
                                                       "subscribed")
    cpu0 = resource.getrusage(resource.RUSAGE_SELF)
    t0 = time.perf_counter()
    try:
        replay = _child(["tools.cli", "replay", str(flight), "--rate", "1", "--connect", ENDPOINT,
                         "--wait-for-subscriber", "10", "--published", str(published),
                         "--realtime-priority", priority])
        out, _ = replay.communicate()
        if replay.returncode != 0:
            raise RuntimeError(f"lsg replay failed:\n{out}")
        time.sleep(1.0)
    finally:
        wall = time.perf_counter() - t0
        cpu1 = resource.getrusage(resource.RUSAGE_SELF)
        final = process.stop()
        if viewer is not None:  # it ends when the server closes
            out, _ = viewer.communicate(timeout=10)
            print(f"  foxglove client (its own process): {out.split()[-1]} messages received", flush=True)
        listener.send_signal(signal.SIGTERM)
        listener.communicate(timeout=10)
    cpu = (cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)
    odometry = [m for m in _jsonl(received) if m["mavpackettype"] == "ODOMETRY"]
    sent = {r["stamp_ns"] // 1000: r["published_ns"] for r in _jsonl(published)}
    return final, log, odometry, sent, cpu, wall


WARMUP_FRAMES = 5  # the first frames after the Zenoh route opens (10-50 ms): reported apart from the percentiles


def _stages(log: Path, odometry: list[dict], sent: dict) -> np.ndarray:
    """Per frame with a pose, in publishing order (ms): Zenoh, queue wait, decode, estimator, ODOMETRY sent,
    MAVLink/UDP to the receiver, total; and the pose's put on Zenoh (after ODOMETRY, not part of the total)."""
    records = {r["stamp_ns"] // 1000: r for r in read_flight_log(log)["/slam/odometry"]}
    rows = []
    for m in sorted(odometry, key=lambda m: m["time_usec"]):
        r = records.get(m["time_usec"])
        if r is None or m["time_usec"] not in sent:
            continue
        pub = sent[m["time_usec"]]
        rows.append(((r["received_ns"] - pub) / 1e6, r["queue_ms"], r["decode_ms"], r["compute_ms"], r["send_ms"],
                     (m["received_ns"] - r["sent_ns"]) / 1e6, (m["received_ns"] - pub) / 1e6, r["pose_put_ms"]))
    return np.array(rows)


STAGES = ("Zenoh: published -> received by the onboard process", "input queue wait", "decode and check",
          "estimator", "ODOMETRY encoded and sent", "MAVLink/UDP to the receiver",
          "total: published -> ODOMETRY received", "(after ODOMETRY) the pose put on Zenoh")
QUEUE, ESTIMATOR, TOTAL = 1, 3, 6


def _print_stages(rows: np.ndarray) -> None:
    """The stage table of ``rows`` after the warm-up frames, and the warm-up frames' worst total."""
    if len(rows) <= WARMUP_FRAMES:
        raise RuntimeError(f"only {len(rows)} frames got a pose: too few for a latency table")
    print(f"the first {WARMUP_FRAMES} frames (route warming up): total up to {rows[:WARMUP_FRAMES, TOTAL].max():.1f} "
          f"ms; the table is over the other {len(rows) - WARMUP_FRAMES}\n")
    rows = rows[WARMUP_FRAMES:]
    print("| stage | p50 ms | p99 ms |")
    print("|---|---|---|")
    for i, name in enumerate(STAGES[:TOTAL + 1]):
        print(f"| {name} | {_percentiles(rows[:, i])} |")
    print(f"| transport added (total - estimator - queue wait) | "
          f"{_percentiles(rows[:, TOTAL] - rows[:, ESTIMATOR] - rows[:, QUEUE])} |")
    print(f"| {STAGES[-1]} | {_percentiles(rows[:, -1])} |")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=400)
    p.add_argument("--view-ab", type=int, default=0, metavar="N",
                   help="instead: N pairs of end-to-end runs with the live view off and on, interleaved (off on, on "
                        "off, ...), and the difference of each pair")
    p.add_argument("overrides", nargs="*", metavar="key.sub=value",
                   help="config overrides of both runs, e.g. zenoh.realtime_priority=null (normal scheduling)")
    a = p.parse_intermixed_args(argv)
    with tempfile.TemporaryDirectory(prefix="lsg-bench-runtime-") as tmp:
        if a.view_ab:
            _view_ab(Path(tmp), a.frames, a.overrides, a.view_ab)
        else:
            _bench(Path(tmp), a.frames, a.overrides)


def _setup(tmp: Path, frames: int, overrides: list[str]):
    """The benchmark's overrides, the indoor config with them and its simulated flight; prints the machine's stalls."""
    over = [f"sim.trajectory.num_frames={frames}", f"zenoh.listen=['{ENDPOINT}']",
            f"mavlink.connection=udpout:127.0.0.1:{MAVLINK}", *overrides]
    cfg = load_config(REPO / "configs" / "sim_indoor.yaml", over)
    flight = tmp / "flight.mcap"
    record_simulation(cfg, flight)
    late = scheduler_stalls()
    print(f"this machine, idle, 1 ms sleeps: overshoot p50 {np.percentile(late, 50):.2f} / p99 "
          f"{np.percentile(late, 99):.2f} / max {late.max():.1f} ms; {100 * np.mean(late > 5):.2f} % late by > 5 ms\n")
    return over, cfg, flight


def _view_ab(tmp: Path, frames: int, overrides: list[str], pairs: int) -> None:
    """``pairs`` pairs of end-to-end runs, live view off / on (a Foxglove client in its own process on every topic),
    the order alternating so that a machine slowing over the runs favours neither; p50 / p99 of the total."""
    over, cfg_off, flight = _setup(tmp, frames, overrides)
    cfg_on = load_config(REPO / "configs" / "sim_indoor.yaml", [*over, "viewer.foxglove=true", "viewer.port=0"])
    table, diffs = [], []
    for pair in range(pairs):
        order = ("off", "on") if pair % 2 == 0 else ("on", "off")
        got = {}
        for view in order:
            cfg = cfg_on if view == "on" else cfg_off
            _, log, odometry, sent, _, _ = _run(cfg, StereoOdometry(cfg), tmp, f"ab{pair}-{view}", flight)
            total = _stages(log, odometry, sent)[WARMUP_FRAMES:, TOTAL]
            got[view] = (np.percentile(total, 50), np.percentile(total, 99), len(total))
        diffs.append((got["on"][0] - got["off"][0], got["on"][1] - got["off"][1]))
        table.append(f"| {pair + 1} | {' then '.join(order)} | {got['off'][0]:.1f} / {got['off'][1]:.1f} | "
                     f"{got['on'][0]:.1f} / {got['on'][1]:.1f} | {diffs[-1][0]:+.1f} / {diffs[-1][1]:+.1f} | "
                     f"{got['off'][2]} / {got['on'][2]} |")
        print(table[-1], flush=True)
    d = np.array(diffs)
    print(f"\nframe published -> ODOMETRY received, live view off vs on (ms), {frames} frames a run:\n\n"
          "| pair | order | off p50 / p99 | on p50 / p99 | on - off p50 / p99 | frames with a pose off / on |\n"
          "|---|---|---|---|---|---|")
    print("\n".join(table))
    print(f"\nmedian difference on - off: p50 {np.median(d[:, 0]):+.1f} ms, p99 {np.median(d[:, 1]):+.1f} ms "
          f"(range p50 {d[:, 0].min():+.1f} .. {d[:, 0].max():+.1f}, p99 {d[:, 1].min():+.1f} .. {d[:, 1].max():+.1f})")


def _bench(tmp: Path, frames: int, overrides: list[str]) -> None:
    over, cfg, flight = _setup(tmp, frames, overrides)
    final, log, odometry, sent, _, _ = _run(cfg, StereoOdometry(cfg), tmp, "e2e", flight)
    rows = _stages(log, odometry, sent)
    print(f"end to end, {len(rows)} of {frames} frames with a pose (dropped {final['frames']['dropped_queue']}), "
          f"20 Hz 640x480 gray, real odometry\n")
    _print_stages(rows)

    cfg10 = load_config(REPO / "configs" / "sim_indoor.yaml",
                        [*over, "rig.rate_hz=10", "sim.trajectory.num_frames=600"])
    flight10 = tmp / "flight10.mcap"
    record_simulation(cfg10, flight10, with_depth=False)
    final, log, odometry, sent, cpu, wall = _run(cfg10, PassThrough(), tmp, "transport", flight10)
    rows = _stages(log, odometry, sent)
    alone = rows[WARMUP_FRAMES:, TOTAL]
    print(f"\ntransport alone (pass-through estimator, 10 Hz 640x480 gray): {final['frames']['processed']} frames, "
          f"{len(odometry)} ODOMETRY received, {100 * np.mean(alone > 5):.1f} % of frames over 5 ms\n")
    _print_stages(rows)
    print(f"CPU of the onboard side: {100 * cpu / wall:.1f} % of one core ({cpu:.2f} s over {wall:.1f} s)")


if __name__ == "__main__":
    main()
