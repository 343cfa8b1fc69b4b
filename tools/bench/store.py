"""The submap store: memory over a long flight, crashes, bytes per km, upload speed and its cost to the frame path.

Every run is the main job's flight path (``tools/main_job.py``: ``lsg onboard`` as its own OS process with its
mapping process, fed in real time over Zenoh, ODOMETRY received over UDP), with the flight folder on.

- ``memory``: the urban drive along the whole KITTI 00 path (4541 frames at 10 Hz, 320x240 to keep the rendering
  short), RSS of the onboard process and of its mapping process sampled every second, against the distance flown
  (the ground-truth path length up to the newest pose the autopilot had). Prints RSS at each km, peak, growth from
  1 km to the end, a linear projection to 10 km; plots it; then the store's bytes per km (Gaussians, keyframe
  database, images) and the upload throughput of that flight folder over loopback with the cap off.
- ``crash``: ``--trials`` (default 20) times, the onboard process and its mapping process are killed with SIGKILL at
  a random moment of a short indoor flight (320x240, submaps of 0.6 m so that several close per run); after each
  kill every closed submap must validate and none listed may be lost; the next trial's start resumes the flight.
- ``latency``: the main job's flight with submaps of 2 m (several close in flight), ``--runs`` times each with a
  ground station fetching them during the flight and without; frame-path latency p99 (frame published ->
  ODOMETRY received) and pose age p99.

    python -m tools.bench.store memory|crash|latency [--runs N] [--trials N] [--frames N]
"""
from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import threading
import time
from pathlib import Path

import numpy as np

from onboard.config import ZenohConfig, load_config
from onboard.io.mcap_log import read_ground_truth
from onboard.submap.format import FlightFormatError, read_flight, read_submap, validate_flight
from tools.main_job import ZENOH_ENDPOINT, OnboardSubprocess, SilentProgress, fly_flight, render_or_reuse

REPO = Path(__file__).resolve().parents[2]
OUT = REPO / "runs" / "bench_store"
SMALL = {"urban": ["rig.width=320", "rig.height=240", "rig.fx=200.0", "rig.fy=200.0", "rig.cx=159.5", "rig.cy=119.5",
                   "stereo.num_disparities=64"],
         "indoor": ["rig.width=320", "rig.height=240", "rig.fx=190.0", "rig.fy=190.0", "rig.cx=159.5",
                    "rig.cy=119.5", "stereo.num_disparities=64"]}


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def _onboard_pid() -> int | None:
    """The pid of a running ``lsg onboard`` (``python -m tools.cli onboard``)."""
    for proc in Path("/proc").glob("[0-9]*"):
        try:
            argv = (proc / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"tools.cli" in argv and b"onboard" in argv:
            return int(proc.name)
    return None


class RssSampler:
    """RSS of the onboard process and its children (the mapping process), every ``period_s``, in a thread."""

    def __init__(self, period_s: float = 1.0) -> None:
        self.samples: list[tuple[int, float, float]] = []  # (wall ns, onboard MB, mapping MB)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(period_s,), daemon=True)
        self._thread.start()

    def _run(self, period_s: float) -> None:
        while not self._stop.wait(period_s):
            pid = _onboard_pid()
            if pid is not None:
                self.samples.append((time.time_ns(), _rss_mb(pid), sum(_rss_mb(c) for c in _children(pid))))

    def stop(self) -> list[tuple[int, float, float]]:
        self._stop.set()
        self._thread.join(5)
        return self.samples


def _distance_at(out: Path, log: Path) -> tuple[np.ndarray, np.ndarray]:
    """(wall ns, distance flown m): for each ODOMETRY the autopilot got, the ground-truth path length to its image."""
    stamps, poses = read_ground_truth(log)
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1))])
    odometry = [json.loads(line) for line in (out / "mavlink_received.jsonl").read_text().splitlines()]
    odometry = [m for m in odometry if m.get("mavpackettype") == "ODOMETRY"]
    wall = np.array([m["received_ns"] for m in odometry], np.int64)
    image = np.array([m["time_usec"] * 1000 for m in odometry], np.int64)
    idx = np.clip(np.searchsorted(stamps, image), 0, len(stamps) - 1)
    order = np.argsort(wall)
    return wall[order], along[idx][order]


def store_bytes(flight_dir: Path) -> dict[str, int]:
    """Bytes on disk of the flight folder by kind."""
    kinds = {"gaussians": 0, "keyframe database": 0, "images": 0, "manifests + flight.json": 0}
    for p in flight_dir.rglob("*"):
        if not p.is_file():
            continue
        n = p.stat().st_size
        kind = "gaussians" if p.suffix == ".ply" else "keyframe database" if p.suffix == ".npz" else \
            "images" if p.parent.name == "images" else "manifests + flight.json"
        kinds[kind] += n
    return kinds


def upload_throughput(flight_dir: Path, cfg) -> dict:
    """Receive ``flight_dir`` over loopback Zenoh (cap off); MB and MB/s."""
    from offboard.receive import FlightReceiver
    from onboard.runtime.transport import open_session
    from onboard.runtime.upload import SubmapUploader

    dest = OUT / "received"
    shutil.rmtree(dest, ignore_errors=True)
    drone = open_session(ZenohConfig(listen=["tcp/127.0.0.1:17631"], realtime_priority=None))
    uploader = SubmapUploader(drone, "bench", flight_dir, cfg.store.model_copy(update={"upload_max_mbps": 0}))
    ground = open_session(ZenohConfig(connect=["tcp/127.0.0.1:17631"], realtime_priority=None))
    try:
        time.sleep(0.5)
        receiver = FlightReceiver(ground, "bench", dest, chunk_kb=cfg.store.upload_chunk_kb)
        t = time.perf_counter()
        ok = receiver.run(retry_s=0.2, give_up_s=30)
        seconds = time.perf_counter() - t
    finally:
        ground.close()
        uploader.close()
        drone.close()
    same = all((dest / p.relative_to(flight_dir)).read_bytes() == p.read_bytes()
               for p in flight_dir.rglob("*") if p.is_file() and p.name not in ("uploaded.json", "resets.json"))
    return {"ok": ok and same, "mb": receiver.bytes_received / 1e6, "s": seconds,
            "mb_per_s": receiver.bytes_received / 1e6 / seconds}


# -- memory -----------------------------------------------------------------------------------------
def memory(frames: int, extra: list[str]) -> None:
    config = str(REPO / "configs" / "sim_urban.yaml")
    overrides = [*SMALL["urban"], f"sim.trajectory.num_frames={frames}", *extra]
    cfg = load_config(config, overrides)
    out = OUT / "memory"
    out.mkdir(parents=True, exist_ok=True)
    log = out / "flight.mcap"
    print(f"rendering / reusing {frames} frames: {render_or_reuse(cfg, log, SilentProgress)}", flush=True)
    sampler = RssSampler(1.0)
    try:
        summary = fly_flight(cfg, config, overrides, log, out, SilentProgress, zenoh_endpoint="tcp/127.0.0.1:7451")
    finally:
        samples = sampler.stop()
    wall, dist = _distance_at(out, log)
    t = np.array([s[0] for s in samples], np.int64)
    keep = (t >= wall[0]) & (t <= wall[-1])  # while the flight is flown (not the start-up, nor the shutdown)
    t, onboard_mb, mapping_mb = t[keep], np.array([s[1] for s in samples])[keep], np.array([s[2] for s in samples])[keep]
    km = dist[np.clip(np.searchsorted(wall, t) - 1, 0, len(dist) - 1)] / 1000
    total = onboard_mb + mapping_mb
    print(f"\nurban drive, {frames} frames ({dist[-1] / 1000:.2f} km), 320x240, map on; poses received "
          f"{summary['odometry_received']} / {summary['frames_published']}, mapping {summary['mapping']['processed']} / "
          f"{summary['mapping']['submitted']} keyframes, {len(summary['flight']['submaps'])} submaps\n")
    print("| distance | onboard process RSS | mapping process RSS | both |")
    print("|---|---|---|---|")
    for mark in np.arange(0.0, km[-1] + 1e-9, 0.5):
        i = min(int(np.searchsorted(km, mark)), len(km) - 1)
        print(f"| {km[i]:.2f} km | {onboard_mb[i]:.0f} MB | {mapping_mb[i]:.0f} MB | {total[i]:.0f} MB |")
    after = km >= 1.0
    growth = 100 * (total[after][-1] - total[after][0]) / total[after][0] if after.any() else float("nan")
    slope = np.polyfit(km[after], total[after], 1)[0] if after.sum() > 10 else float("nan")
    print(f"\npeak {total.max():.0f} MB (onboard {onboard_mb.max():.0f}, mapping {mapping_mb.max():.0f}); growth from "
          f"1 km to the end {growth:+.1f} %; slope after 1 km {slope:+.1f} MB/km -> projected at 10 km "
          f"{total[after][-1] + slope * (10 - km[-1]):.0f} MB")
    _plot(km, onboard_mb, mapping_mb, out / "rss.png")
    flight_dir = out / "flight"
    kinds = store_bytes(flight_dir)
    print(f"\nstore: {sum(kinds.values()) / 1e6:.1f} MB for {dist[-1] / 1000:.2f} km\n")
    print("| kind | MB | MB per km |")
    print("|---|---|---|")
    for kind, n in kinds.items():
        print(f"| {kind} | {n / 1e6:.1f} | {n / 1e6 / (dist[-1] / 1000):.1f} |")
    up = upload_throughput(flight_dir, cfg)
    print(f"\nupload over loopback, cap off: {up['mb']:.1f} MB in {up['s']:.1f} s = {up['mb_per_s']:.1f} MB/s; "
          f"received flight identical: {up['ok']}")
    (out / "memory.json").write_text(json.dumps({"km": km.tolist(), "onboard_mb": onboard_mb.tolist(),
                                                 "mapping_mb": mapping_mb.tolist(), "store_bytes": kinds,
                                                 "upload": up, "summary": summary}, indent=1))


def _plot(km, onboard_mb, mapping_mb, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(km, onboard_mb + mapping_mb, label="both")
    ax.plot(km, onboard_mb, label="onboard process")
    ax.plot(km, mapping_mb, label="mapping process")
    ax.set_xlabel("distance flown (km)")
    ax.set_ylabel("RSS (MB)")
    ax.set_ylim(bottom=0)
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"plot: {path}")


# -- crash ------------------------------------------------------------------------------------------
def crash(trials: int, seed: int, extra: list[str]) -> None:
    from onboard.runtime.transport import open_session
    from tools.replay import replay

    config = str(REPO / "configs" / "sim_indoor.yaml")
    overrides = [*SMALL["indoor"], "sim.trajectory.num_frames=240", "sim.trajectory.start_s=10.0",
                 "submap.length_m=0.6", "gs.keyframe_translation_m=0.1", *extra]
    cfg = load_config(config, overrides)
    out = OUT / "crash"
    out.mkdir(parents=True, exist_ok=True)
    log = out / "flight.mcap"
    print(f"rendering / reusing: {render_or_reuse(cfg, log, SilentProgress)}", flush=True)
    flight_dir = out / "flight"
    shutil.rmtree(flight_dir, ignore_errors=True)
    rng = random.Random(seed)
    rows = []
    print("\n| trial | killed after | submaps listed | written, not listed yet | valid | all valid | lost | "
          "half-written | flight segment killed |")
    print("|---|---|---|---|---|---|---|---|---|")
    for trial in range(trials + 1):
        onboard = OnboardSubprocess(config, overrides, out / "onboard.mcap", "udpout:127.0.0.1:14559",
                                    "tcp/127.0.0.1:7453", flight_dir, echo=False)
        onboard.wait_ready(cfg.gs.live_start_timeout_s + 60)
        segments = len(read_flight(flight_dir)["segments"])
        zcfg = ZenohConfig(prefix=cfg.zenoh.prefix, connect=["tcp/127.0.0.1:7453"], realtime_priority=None)
        session = open_session(zcfg)
        last = trial == trials
        player = threading.Thread(target=lambda: replay(log, zcfg, 1.0, session=session, wait_for_subscriber_s=30))
        player.start()
        if last:  # the flight the last restart resumed, flown to its end and stopped cleanly
            player.join()
            onboard.terminate()
            session.close()
            break
        delay = rng.uniform(2.0, 11.0)
        time.sleep(delay)
        pids = [onboard.proc.pid, *_children(onboard.proc.pid)]
        for pid in pids:  # the power goes: both processes at once
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        onboard.proc.wait(10)
        player.join()
        session.close()
        time.sleep(0.3)
        listed = [e["id"] for e in read_flight(flight_dir)["submaps"]]
        staging = len(list(flight_dir.glob(".submap_*.staging")))  # half-written: removed by the next start
        unlisted = [p for p in flight_dir.glob("submap_*") if int(p.name[7:]) not in listed]  # listed again by it
        try:  # every closed submap, as the ground will read it
            valid = [m.submap_id for m in validate_flight(flight_dir, with_images=True)]
            valid += [read_submap(p, with_images=True).submap_id for p in unlisted]
            error = ""
        except FlightFormatError as e:
            valid, error = [], str(e)
        lost = sorted(set(listed) - set(valid))
        rows.append({"trial": trial, "delay_s": delay, "listed": len(listed), "valid": len(valid), "lost": lost,
                     "error": error, "staging": staging, "unlisted": len(unlisted), "segments": segments})
        print(f"| {trial + 1} | {delay:.1f} s | {len(listed)} | {len(unlisted)} | {len(valid)} | "
              f"{'yes' if not error else error} | {len(lost)} | {staging} | {segments} |", flush=True)
    flight = read_flight(flight_dir)
    valid = validate_flight(flight_dir, with_images=True)
    segments = len(flight["segments"])
    print(f"\n{trials} kills: {sum(len(r['lost']) for r in rows)} submaps lost, "
          f"{sum(bool(r['error']) for r in rows)} folders invalid, {sum(r['staging'] for r in rows)} half-written "
          f"submaps (removed at restart), {sum(r['unlisted'] for r in rows)} written but not yet listed (listed "
          f"again at restart); {segments - 1} of {trials} restarts resumed the flight as a new segment; it ends with "
          f"{len(valid)} "
          f"valid submaps, complete: {flight['complete']}")
    (out / "crash.json").write_text(json.dumps(rows, indent=1))


# -- latency ----------------------------------------------------------------------------------------
def latency(runs: int, extra: list[str]) -> None:
    from offboard.receive import FlightReceiver
    from onboard.runtime.transport import open_session

    config = str(REPO / "configs" / "sim_indoor.yaml")
    overrides = ["submap.length_m=2.0", *extra]
    cfg = load_config(config, overrides)
    out = OUT / "latency"
    out.mkdir(parents=True, exist_ok=True)
    log = out / "flight.mcap"
    print(f"rendering / reusing: {render_or_reuse(cfg, log, SilentProgress)}", flush=True)
    rows = ["| run | ground fetching | poses received | latency p50 / p99 | pose age p99 | submaps | received | "
            "MB received |", "|---|---|---|---|---|---|---|---|"]
    results = {False: [], True: []}
    for run in range(runs):
        for fetching in (False, True):
            receiver_thread, receiver, session = None, None, None
            if fetching:
                session = open_session(ZenohConfig(connect=[ZENOH_ENDPOINT], realtime_priority=None))
                receiver = FlightReceiver(session, cfg.zenoh.prefix, out / "received", timeout_s=2.0)
                shutil.rmtree(out / "received", ignore_errors=True)
                receiver_thread = threading.Thread(target=receiver.run, kwargs={"retry_s": 0.5, "give_up_s": 60},
                                                   daemon=True)
                receiver_thread.start()
            s = fly_flight(cfg, config, overrides, log, out / f"run_{run}_{int(fetching)}", SilentProgress)
            received = "-"
            if fetching:
                receiver_thread.join(90)
                session.close()
                received = str(len(list((out / "received").glob("submap_*"))))
            results[fetching].append(s)
            rows.append(f"| {run + 1} | {'yes' if fetching else 'no'} | {s['odometry_received']} / "
                        f"{s['frames_published']} | {s['latency_ms']['p50']:.1f} / {s['latency_ms']['p99']:.1f} ms | "
                        f"{s['pose_age_ms']['p99']:.1f} ms | {len(s['flight']['submaps'])} | {received} | "
                        f"{(receiver.bytes_received / 1e6 if receiver else 0):.1f} |")
    print("\n" + "\n".join(rows) + "\n")
    for fetching in (False, True):
        p99 = [s["latency_ms"]["p99"] for s in results[fetching]]
        print(f"{'with' if fetching else 'without'} the ground fetching: latency p99 worst {max(p99):.1f} ms, "
              f"median {np.median(p99):.1f} ms")
    worst = max(s["latency_ms"]["p99"] for s in results[True]) / max(s["latency_ms"]["p99"] for s in results[False])
    print(f"worst p99 with / without: {100 * (worst - 1):+.0f} % (target: within +20 %)")


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("what", choices=("memory", "crash", "latency"))
    p.add_argument("--frames", type=int, default=4541, help="memory: frames of the KITTI 00 path")
    p.add_argument("--trials", type=int, default=20, help="crash: kills")
    p.add_argument("--runs", type=int, default=3, help="latency: runs with and without the ground fetching")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("overrides", nargs="*", metavar="key.sub=value")
    a = p.parse_args(argv)
    if a.what == "memory":
        memory(a.frames, a.overrides)
    elif a.what == "crash":
        crash(a.trials, a.seed, a.overrides)
    else:
        latency(a.runs, a.overrides)


if __name__ == "__main__":
    main()
