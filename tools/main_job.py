"""The README's main job: a simulated flight through the whole onboard system, end to end.

1. render the simulated stereo flight to an MCAP log (reused when the config has not changed);
2. start a MAVLink receiver standing for the autopilot and the onboard process (``lsg onboard``,
   a separate OS process) on loopback;
3. replay the log over Zenoh in real time into the onboard process;
4. stop the onboard process with SIGTERM, as a companion computer's service manager would;
5. evaluate the ODOMETRY poses the receiver got against the ground truth (both in the local FRD
   frame): ATE, KITTI drift, latency frame published -> ODOMETRY received, frames dropped.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from onboard.config import Config, ZenohConfig
from onboard.geometry.se3 import make_pose, quat_to_rot
from onboard.io.mcap_log import McapLogReader, read_ground_truth
from onboard.io.trajectory_files import write_tum
from onboard.runtime.mavlink_out import FrdConverter
from onboard.runtime.messages import decode_status
from onboard.runtime.process import OnboardProcess
from onboard.runtime.transport import keys, open_session
from tools.mavlink_listener import MavlinkListener
from tools.replay import replay

ZENOH_ENDPOINT = "tcp/127.0.0.1:7447"
MAVLINK_PORT = 14550


def _config_digest(cfg: Config) -> str:
    """What a rendered flight depends on: the rig and the simulation (not the estimator's settings)."""
    return hashlib.sha256(cfg.model_dump_json(include={"rig", "sim"}).encode()).hexdigest()[:16]


def render_or_reuse(cfg: Config, log: Path, progress: Callable) -> str:
    """The flight log for ``cfg``: reused when a complete log of the same config is there."""
    from tools.sim.simulator import record_simulation

    digest = _config_digest(cfg)
    stamp = log.with_suffix(".config-digest")
    if log.is_file() and stamp.is_file() and stamp.read_text().strip() == digest:
        try:
            if len(McapLogReader(log)) == cfg.sim.trajectory.num_frames:
                return "reused"
        except Exception:  # an unreadable old log is simply rendered again
            pass
    summary = record_simulation(cfg, log, progress=progress)
    stamp.write_text(digest + "\n")
    return f"rendered {summary['frames']} frames at {summary['fps']:.1f} frames/s"


class SilentProgress:
    """A progress factory (and the progress it makes) that prints nothing: for benchmarks that print their own lines."""

    def __init__(self, *_):
        pass

    def __call__(self, *_):
        pass


class OnboardSubprocess:
    """``lsg onboard`` as a child process, its output relayed with a prefix."""

    def __init__(self, config: str, overrides: list[str], log: Path, mavlink: str,
                 endpoint: str = ZENOH_ENDPOINT, flight_dir: Optional[Path] = None, echo: bool = True) -> None:
        """echo: relay the process's lines (prefixed) to this one's output."""
        self.echo = echo
        cmd = [sys.executable, "-m", "tools.cli", "onboard", "--config", config, "--listen", endpoint,
               "--mavlink", mavlink, "--log", str(log), "--print-every", "5",
               *(["--flight-dir", str(flight_dir)] if flight_dir is not None else []), *overrides]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.ready = threading.Event()
        self.final: dict = {}
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            line = line.rstrip()
            self.lines.append(line)
            if line == "onboard: ready":
                self.ready.set()
            if line.startswith("onboard: stopped; final status "):
                self.final = json.loads(line.split("final status ", 1)[1])
            elif self.echo:
                print(f"      | {line}", flush=True)

    def wait_ready(self, timeout: float) -> None:
        """Until its "ready" line; RuntimeError with its last lines at once if it exits first, or after ``timeout``."""
        deadline = time.monotonic() + timeout
        while not self.ready.wait(0.2):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                break
        if not self.ready.is_set() or self.proc.poll() is not None:
            self.proc.kill()
            self._reader.join(5)  # the lines it printed before it died
            code = self.proc.wait()
            raise RuntimeError(f"the onboard process did not start (exit code {code}):\n" + "\n".join(self.lines[-20:]))

    def terminate(self, timeout: float = 150.0) -> dict:
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise RuntimeError(f"the onboard process did not stop within {timeout:g} s of SIGTERM") from None
        self._reader.join(5)
        if self.proc.returncode != 0:
            raise RuntimeError(f"the onboard process exited with {self.proc.returncode}:\n" + "\n".join(self.lines[-20:]))
        return self.final


def _all_accounted(status: dict, sent: int) -> bool:
    """Every published frame received and either processed, dropped or skipped, per the onboard status."""
    f = status.get("frames")
    if not f or f["received"] < sent or f["queued"]:
        return False
    done = f["processed"] + f["dropped_queue"] + sum(f[k] for k in OnboardProcess.SKIP_KINDS)
    return done >= f["received"]


def received_trajectory(odometry: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """ODOMETRY messages -> (stamps_ns, body poses in local FRD), by time_usec."""
    stamps = np.array([m["time_usec"] * 1000 for m in odometry], dtype=np.int64)  # evaluation tolerates the < 1 us
    poses = np.stack([make_pose(quat_to_rot(np.array(m["q"])), [m["x"], m["y"], m["z"]]) for m in odometry])
    return stamps, poses


def ground_truth_frd(log: Path, T_body_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The log's ground-truth camera poses as body poses in the local FRD frame of the first one."""
    stamps, poses = read_ground_truth(log)
    frd = FrdConverter(T_body_cam)
    body = []
    for s, T in zip(stamps, poses):
        b = frd.convert(int(s), T)
        body.append(make_pose(quat_to_rot(b.quaternion), b.position))
    return stamps, np.stack(body)


def pose_gaps_s(odometry: list[dict]) -> np.ndarray:
    """Wall-clock gaps (s) between consecutive ODOMETRY messages as the autopilot received them."""
    received = np.sort(np.array([m["received_ns"] for m in odometry], dtype=np.int64))
    return np.diff(received) / 1e9


def fly_flight(cfg: Config, config_path: str, overrides: list[str], log: Path, out: Path, progress_factory,
               mavlink_port: int = MAVLINK_PORT, zenoh_endpoint: str = ZENOH_ENDPOINT) -> dict:
    """Steps 2-5 on a rendered flight log: the onboard process (its own OS process) fed in real time over Zenoh,
    ODOMETRY received over UDP and evaluated. Returns the summary (also written to ``out/summary.json``)."""
    from offboard.evaluation.report import evaluate_trajectory, write_report
    from onboard.runtime.flight_log import read_flight_log

    out.mkdir(parents=True, exist_ok=True)
    shutil.rmtree(out / "flight", ignore_errors=True)  # a new flight each run (a folder left there would be resumed)
    t0 = time.perf_counter()
    print(f"[2/5] starting the MAVLink receiver (udpin:127.0.0.1:{mavlink_port}) and the onboard process", flush=True)
    # the autopilot stand-in receives at the transport's priority (a real autopilot has its own processor)
    listener = MavlinkListener(f"udpin:127.0.0.1:{mavlink_port}", cfg.zenoh.realtime_priority).start()
    onboard = OnboardSubprocess(config_path, overrides, out / "onboard.mcap", f"udpout:127.0.0.1:{mavlink_port}",
                                zenoh_endpoint, out / "flight" if cfg.gs.enabled else None)
    try:
        onboard.wait_ready(cfg.gs.live_start_timeout_s + 120)
        print(f"[3/5] replaying the flight over Zenoh in real time ({cfg.rig.rate_hz:g} Hz) into the onboard process",
              flush=True)
        zcfg = ZenohConfig(prefix=cfg.zenoh.prefix, connect=[zenoh_endpoint],
                           realtime_priority=cfg.zenoh.realtime_priority)
        session = open_session(zcfg)
        status: dict = {}
        sub = session.declare_subscriber(keys(cfg.zenoh.prefix)["status"],
                                         lambda s: status.update(decode_status(s.payload.to_bytes())))
        try:
            sent = replay(log, zcfg, rate=1.0, session=session, progress=progress_factory("replay"),
                          wait_for_subscriber_s=30.0)
            # let the last frames through the estimator (its status tells when every frame is accounted for)
            deadline = time.time() + 120
            while time.time() < deadline and not _all_accounted(status, sent["sent"]):
                time.sleep(0.1)
            time.sleep(0.3)  # the last ODOMETRY on its way over UDP
        finally:
            sub.undeclare()
            session.close()
        print("[4/5] stopping the onboard process (SIGTERM)", flush=True)
        final = onboard.terminate()
    finally:
        if onboard.proc.poll() is None:
            onboard.proc.kill()
        listener.stop()
    listener.save(out / "mavlink_received.jsonl")

    print("[5/5] evaluating the poses the autopilot received against the ground truth", flush=True)
    odometry = listener.of_type("ODOMETRY")
    if not odometry:
        raise RuntimeError("the MAVLink receiver got no ODOMETRY message")
    est = received_trajectory(odometry)
    gt = ground_truth_frd(log, cfg.rig.T_body_cam_matrix)
    write_tum(out / "received_frd.tum", *est)
    write_tum(out / "ground_truth_frd.tum", *gt)
    report, assoc = evaluate_trajectory(est, gt, align="se3", name="poses received over MAVLink (local FRD)")
    paths = write_report(report, assoc, out / "report")
    published = {stamp // 1000: wall for stamp, wall in sent["published"]}  # ODOMETRY carries microseconds
    latency_ms = np.array([(m["received_ns"] - published[m["time_usec"]]) / 1e6 for m in odometry
                           if m["time_usec"] in published])
    records = read_flight_log(out / "onboard.mcap")["/slam/odometry"]
    age_ms = np.array([r["age_ms"] for r in records if not r["withheld_stale"]])
    gaps = pose_gaps_s(odometry)
    frames = final.get("frames", {})
    duration_s = (sent["published"][-1][1] - sent["published"][0][1]) / 1e9 if len(sent["published"]) > 1 else 0.0
    summary = {
        "frames_published": sent["sent"],
        "odometry_received": len(odometry),
        "frames_dropped": frames.get("dropped_queue"),
        "frames_skipped": {k: frames.get(k) for k in OnboardProcess.SKIP_KINDS},
        "withheld_stale": frames.get("withheld_stale"),
        "resets": int(max(m["reset_counter"] for m in odometry)),
        "ate_rmse_m": report["ate_m"]["rmse"],
        "kitti_translation_pct": report["kitti"]["translation_pct"],
        "path_length_m": report["kitti"]["path_length_m"],
        "latency_ms": {"p50": float(np.percentile(latency_ms, 50)), "p99": float(np.percentile(latency_ms, 99))},
        "longest_gap_ms": float(gaps.max() * 1e3) if len(gaps) else None,
        "gaps_over_300ms": int((gaps > 0.3).sum()),
        "pose_age_ms": {"p50": float(np.percentile(age_ms, 50)), "p99": float(np.percentile(age_ms, 99)),
                        "max": float(age_ms.max())},
        "tracker_ms_p50": float(np.percentile([r["compute_ms"] for r in records if not r["keyframe"]] or [0], 50)),
        "keyframes_per_s": sum(r["keyframe"] for r in records) / duration_s if duration_s else None,
        "degraded_statuses": sum(bool(s.get("degraded")) for s in read_flight_log(out / "onboard.mcap")["/slam/status"]),
        "mapping": final.get("mapping"),
        "flight": _flight_summary(out / "flight", log),
        "wall_s": time.perf_counter() - t0,
        "report": str(paths["markdown"]),
        "plot": str(paths["plot"]),
        "flight_log": str(out / "onboard.mcap"),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def run_main_job(cfg: Config, config_path: str, overrides: list[str], out: Path, progress_factory) -> dict:
    """Render (or reuse) the flight, then :func:`fly_flight`; returns the summary that is printed."""
    out.mkdir(parents=True, exist_ok=True)
    log = out / "flight.mcap"
    t0 = time.perf_counter()
    print(f"[1/5] simulated flight ({config_path}, {cfg.sim.trajectory.num_frames} frames) -> {log}", flush=True)
    print(f"      {render_or_reuse(cfg, log, progress_factory('simulate'))}", flush=True)
    summary = fly_flight(cfg, config_path, overrides, log, out, progress_factory)
    summary["wall_s"] = time.perf_counter() - t0
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _flight_summary(flight_dir: Path, log: Path) -> Optional[dict]:
    """The flight folder the onboard process wrote, every submap validated, with its mapping keyframes' ATE against
    the ground truth of the flight's ``log`` (None when there is no folder)."""
    from onboard.submap.format import FlightFormatError, read_flight, validate_flight

    if not (flight_dir / "flight.json").exists():
        return None
    try:
        flight = read_flight(flight_dir)
        submaps = validate_flight(flight_dir)
    except FlightFormatError as e:
        return {"dir": str(flight_dir), "error": str(e)}
    return {"dir": str(flight_dir), "complete": bool(flight.get("complete")),
            "submaps": [{"id": m.submap_id, "keyframes": len(m.keyframes), "gaussians": len(m.gaussians),
                         "images": len(m.images), "length_m": round(m.length_m, 2)} for m in submaps],
            "mb": round(sum(e["bytes"] for e in flight["submaps"]) / 1e6, 2),
            "keyframe_ate_m": keyframe_ate([m.keyframes for m in submaps], read_ground_truth(log))}


def keyframe_ate(databases: list, ground_truth: tuple[np.ndarray, np.ndarray]) -> Optional[dict]:
    """ATE RMSE (SE(3)-aligned, m) of the mapping keyframes of a flight's keyframe databases (a boundary keyframe
    shared by two submaps counted once): ``odometry``, their odometry poses, against ``kept``, the poses the map's
    tracking kept (what corrected the poses sent), in one flight; ground_truth: (stamps_ns, (N, 4, 4) T_world_cam).
    None with fewer than three keyframes."""
    from offboard.evaluation.trajectory_metrics import associate_and_align, ate

    stamps = np.concatenate([db.stamps_ns for db in databases]) if databases else np.zeros(0, np.int64)
    if len(np.unique(stamps)) < 3:
        return None
    stamps, first = np.unique(stamps, return_index=True)
    out = {"keyframes": len(stamps)}
    for name, attr in (("odometry", "T_odometry"), ("kept", "T_world_cam")):
        poses = np.concatenate([getattr(db, attr) for db in databases])[first]
        out[name] = ate(associate_and_align((stamps, poses), ground_truth))["rmse"]
    return out


def _per(m: dict, key: str) -> str:
    return f"{m[key] / m['processed']:.1f}" if m["processed"] else "n/a"


def _map_rows(s: dict) -> list[str]:
    m = s.get("mapping")
    if not m:
        return ["| Gaussian map | off (gs.enabled: false) |"]
    kept = 100 * m["processed"] / m["submitted"] if m["submitted"] else 0.0
    f = s.get("flight") or {}
    if "error" in f:
        stored = f"invalid: {f['error']}"
    else:
        parts = [f"{sm['id']}: {sm['keyframes']} keyframes, {sm['gaussians']} Gaussians" for sm in f.get("submaps", [])]
        stored = f"{len(parts)} submap{'' if len(parts) == 1 else 's'}, {f.get('mb', 0)} MB, all valid " \
            f"({'; '.join(parts)}) in {f.get('dir')}"
    return [f"| mapping keyframes mapped / offered (the others only catalogued) | {m['processed']} / "
            f"{m['submitted']} ({kept:.0f} %; {m['dropped_backlog']} catalogued) |",
            f"| GS tracking: tracked / rejected / no time (mapped only) / skipped | {m['tracked']} / {m['rejected']} / "
            f"{m['untracked']} / {m['skipped']} |",
            f"| iterations per mapped keyframe: mapping / tracking (mean); seeded only (others waited) | "
            f"{_per(m, 'mapping_iterations')} / {_per(m, 'tracking_iterations')}; {m.get('seeded_only', 0)} |",
            f"| flight folder | {stored} |",
            f"| mapping keyframes' ATE: odometry alone -> kept (tracked on the map) | {_keyframe_ate(f)} |"]


def _keyframe_ate(flight: dict) -> str:
    k = flight.get("keyframe_ate_m")
    return "n/a" if not k else f"{k['odometry']:.4f} -> {k['kept']:.4f} m ({k['keyframes']} keyframes)"


def format_main_summary(s: dict) -> str:
    drift = "n/a" if s["kitti_translation_pct"] is None else f"{s['kitti_translation_pct']:.2f} %"
    return "\n".join([
        "",
        "| result | value |",
        "|---|---|",
        f"| frames published / ODOMETRY received | {s['frames_published']} / {s['odometry_received']} |",
        f"| frames dropped (queue) / skipped | {s['frames_dropped']} / {sum(v or 0 for v in s['frames_skipped'].values())} |",
        f"| re-initialisations (reset_counter) | {s['resets']} |",
        f"| ATE RMSE (SE(3)-aligned) | {s['ate_rmse_m']:.3f} m over {s['path_length_m']:.1f} m |",
        f"| KITTI translational drift | {drift} |",
        f"| latency frame published -> ODOMETRY received | p50 {s['latency_ms']['p50']:.1f} ms, "
        f"p99 {s['latency_ms']['p99']:.1f} ms |",
        f"| longest gap between poses / gaps over 300 ms | {s['longest_gap_ms']:.0f} ms / {s['gaps_over_300ms']} |",
        f"| pose age when sent (image -> ODOMETRY out) | p50 {s['pose_age_ms']['p50']:.1f} ms, p99 "
        f"{s['pose_age_ms']['p99']:.1f} ms, max {s['pose_age_ms']['max']:.1f} ms; {s['withheld_stale']} withheld |",
        *_map_rows(s),
        f"| wall time | {s['wall_s']:.0f} s |",
        "",
        f"report: {s['report']}; plot: {s['plot']}; onboard flight log: {s['flight_log']}",
    ])
