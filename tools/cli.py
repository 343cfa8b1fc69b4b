"""``lsg``: the project's command line (simulate, convert, replay, evaluate, odometry, onboard, offboard, autopilot,
main)."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
DEFAULT_SIM_CONFIG = REPO / "configs" / "sim_indoor.yaml"


class _Progress:
    """One self-overwriting line on a terminal, a line every 10 % otherwise."""

    def __init__(self, label: str):
        self.label, self.t0, self.last_pct = label, time.perf_counter(), -1

    def __call__(self, done: int, total: int, *_):
        pct = int(100 * done / max(total, 1))
        el = time.perf_counter() - self.t0
        msg = f"{self.label}: {done}/{total} ({pct}%) {el:.0f} s, {done / max(el, 1e-9):.1f} frames/s"
        if sys.stderr.isatty():
            print("\r" + msg, end="\n" if done == total else "", file=sys.stderr, flush=True)
        elif pct // 10 != self.last_pct // 10 or done == total:
            print(msg, file=sys.stderr, flush=True)
        self.last_pct = pct


def _cmd_simulate(a) -> int:
    from onboard.config import load_config
    from tools.sim.simulator import record_simulation

    cfg = load_config(a.config, a.overrides)
    out = Path(a.output)
    summary = record_simulation(cfg, out, with_depth=not a.no_depth, progress=_Progress("simulate"))
    print(f"wrote {summary['frames']} frames to {out} ({summary['fps']:.1f} frames/s rendering, "
          f"world built in {summary['world_build_s']:.1f} s)")
    return 0


def _cmd_convert(a) -> int:
    from tools.convert import convert

    r = convert(a.src, a.dst, a.to, src_kind=a.src_kind, sequence=a.sequence, color=a.color,
                image_format=a.image_format, progress=_Progress("convert"))
    print(f"wrote {r['frames']} frames to {a.dst} ({a.to}); skipped {r['skipped']}")
    for reason in r["skip_reasons"][:10]:
        print(f"  skipped: {reason}")
    return 0


def _cmd_replay(a) -> int:
    from onboard.config import ZenohConfig
    from tools.replay import replay

    priority = {} if a.realtime_priority is None else {"realtime_priority": a.realtime_priority or None}
    zcfg = ZenohConfig(prefix=a.prefix, mode=a.mode, connect=a.connect, listen=a.listen,
                       shared_memory=not a.no_shared_memory, **priority)
    r = replay(a.src, zcfg, rate=a.rate, encoding=a.encoding, progress=_Progress("replay"),
               wait_for_subscriber_s=a.wait_for_subscriber)
    print(f"published {r['sent']} frames on {a.prefix}/camera/stereo in {r['seconds']:.1f} s; skipped {r['skipped']}")
    if a.published:
        with open(a.published, "w") as f:
            for stamp_ns, wall_ns in r["published"]:
                f.write(json.dumps({"stamp_ns": stamp_ns, "published_ns": wall_ns}) + "\n")
        print(f"publish times: {a.published}")
    return 0


def _evaluate(est_path, gt_path, est_format, gt_format, est_times, gt_times, align, out, name):
    from offboard.evaluation.report import evaluate_trajectory, write_report
    from onboard.io.trajectory_files import load_trajectory

    est = load_trajectory(est_path, est_format, est_times)
    gt = load_trajectory(gt_path, gt_format, gt_times)
    report, assoc = evaluate_trajectory(est, gt, align=align, name=name)
    paths = write_report(report, assoc, out)
    return report, paths


def _cmd_evaluate(a) -> int:
    report, paths = _evaluate(a.estimate, a.gt, a.est_format, a.gt_format, a.est_times, a.gt_times,
                              a.align, a.out, a.name or Path(a.estimate).name)
    print(paths["markdown"].read_text())
    print(f"report: {paths['json']}, {paths['markdown']}; plot: {paths['plot']}")
    return 0


def _cmd_odometry(a) -> int:
    from onboard.config import ConfigError, load_config
    from onboard.io.sequences import open_sequence
    from tools.run_odometry import format_summary, run_odometry

    cfg = load_config(a.config, a.overrides)
    if a.sequence == "sim":
        if cfg.sim is None:
            raise ConfigError(f"{a.config} has no sim: section; give a sequence path or a simulator config")
        from tools.sim.simulator import StereoSimulator

        sequence = StereoSimulator(cfg)
        name = f"{Path(a.config).stem} (simulated, {len(sequence)} frames)"
    else:
        sequence = open_sequence(a.sequence, a.kind, sequence=a.kitti_sequence, color=cfg.rig.channels == 3)
        name = Path(a.sequence).name
    frames = iter(sequence)
    total = len(sequence) if a.frames is None else min(a.frames, len(sequence))
    if a.frames is not None:
        import itertools

        frames = itertools.islice(frames, a.frames)
    summary = run_odometry(frames, cfg, a.out, total=total, progress=_Progress("odometry"), name=name)
    print(format_summary(summary))
    skipped = getattr(sequence, "skipped", None)
    if skipped is not None and skipped.count:
        print(f"  skipped {skipped.count} unreadable frames, e.g. {skipped.reasons[0]}")
    print(f"trajectory: {Path(a.out) / 'trajectory.tum'}, {Path(a.out) / 'trajectory_kitti.txt'}")
    if "report" in summary:
        print(f"report: {summary['report']}; plot: {summary['plot']}")
    return 0


def refuse_overridden(overrides: list[str], keys: dict[str, str]) -> None:
    """ConfigError naming the key when an override sets one of ``keys`` (key -> why the command cannot honour it)."""
    from onboard.config import ConfigError

    for o in overrides:
        key = o.partition("=")[0].strip()
        for refused, why in keys.items():
            if key == refused or key.startswith(refused + ".") or refused.startswith(key + "."):
                raise ConfigError(f"override {o!r}: {refused} {why}")


def _cmd_onboard(a) -> int:
    """The onboard process until SIGINT / SIGTERM; a status line every ``--print-every`` seconds."""
    import signal
    import threading

    from onboard.config import load_config
    from onboard.pipeline import SlamEstimator
    from onboard.runtime.process import OnboardProcess

    refuse_overridden(a.overrides, {k: f"is given by {opt} too: use one of them" for k, opt in
                                    (("zenoh.listen", "--listen"), ("zenoh.connect", "--connect"),
                                     ("mavlink.connection", "--mavlink")) if getattr(a, opt[2:])})
    overrides = list(a.overrides)
    overrides += [f"zenoh.listen={json.dumps(a.listen)}"] if a.listen else []
    overrides += [f"zenoh.connect={json.dumps(a.connect)}"] if a.connect else []
    overrides += [f"mavlink.connection={a.mavlink}"] if a.mavlink else []
    cfg = load_config(a.config, overrides)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    if cfg.gs.enabled:
        print("onboard: starting the mapping process", flush=True)
    estimator = SlamEstimator(cfg, flight_dir=a.flight_dir)
    if estimator.flight is not None:
        f = estimator.flight
        print(f"onboard: flight {f.flight_id} in {a.flight_dir}: " + (
            f"resumed with submap {f.first_submap} (new odometry origin; reset_counter from {f.reset_offset})"
            if f.resumed else "new"), flush=True)
    process = OnboardProcess(cfg, estimator, log_path=a.log, flight_dir=estimator.flight_dir).start()
    print(f"onboard: listening on {cfg.zenoh.prefix}/camera/stereo (zenoh {cfg.zenoh.mode}, listen {cfg.zenoh.listen}, "
          f"connect {cfg.zenoh.connect}); MAVLink to {cfg.mavlink.connection}; log {a.log}", flush=True)
    print("onboard: ready", flush=True)
    while not stop.wait(a.print_every) and not process.failed.is_set():
        st = process.status()
        f = st["frames"]
        m = st.get("mapping")
        mapping = "" if m is None else (f"; map: {m['processed']} of {m['submitted']} mapping keyframes, "
                                        f"{m['dropped_backlog']} only catalogued, {m['gaussians']} Gaussians in submap "
                                        f"{m['submap']}")
        print(f"onboard: {st['tracking']}; frames received {f['received']}, processed {f['processed']}, dropped "
              f"{f['dropped_queue']}, skipped {sum(f[k] for k in OnboardProcess.SKIP_KINDS)}; latency p50 "
              f"{st['latency_receive_to_mavlink']['p50_ms']} ms{mapping}", flush=True)
    final = process.stop()
    print("onboard: stopped; final status " + json.dumps(final), flush=True)
    if process.failed.is_set():
        print(f"onboard: {final['health']}; exiting with 3 for the supervisor to restart the process", flush=True)
        return 3
    return 0


def _cmd_offboard_receive(a) -> int:
    """Fetch a flight's submaps from the drone over Zenoh until the flight is complete (or Ctrl-C)."""
    from offboard.receive import FlightReceiver
    from onboard.config import ZenohConfig
    from onboard.runtime.transport import open_session

    session = open_session(ZenohConfig(prefix=a.prefix, mode=a.mode, connect=a.connect, listen=a.listen))
    receiver = FlightReceiver(session, a.prefix, a.out, a.chunk_kb, a.timeout,
                              progress=lambda m: print(f"receive: {m}", flush=True))
    t0 = time.perf_counter()
    try:
        done = receiver.run(until_complete=not a.forever, retry_s=a.retry, give_up_s=a.give_up)
    finally:
        session.close()
    el = time.perf_counter() - t0
    print(f"receive: {'flight complete' if done else 'gave up'}: {receiver.bytes_received / 1e6:.1f} MB in {el:.0f} s "
          f"-> {a.out}", flush=True)
    return 0 if done else 1


def _cmd_offboard_check(a) -> int:
    """Validate a flight folder (received or copied by hand) and list its submaps."""
    from onboard.submap.format import read_flight, validate_flight

    flight = read_flight(a.flight_dir)
    submaps = validate_flight(a.flight_dir, with_images=True)
    print(f"flight {flight['flight_id']} ({flight['created_utc']}, rig {flight['rig'].get('name')}): "
          f"{len(submaps)} submaps on disk, {'complete' if flight.get('complete') else 'not complete'}, "
          f"{len(flight['segments'])} segment(s)")
    print("| submap | keyframes | Gaussians | images | length | time span |")
    print("|---|---|---|---|---|---|")
    for m in submaps:
        span = (m.keyframes.stamps_ns.max() - m.keyframes.stamps_ns.min()) / 1e9 if len(m.keyframes) else 0.0
        print(f"| {m.submap_id} | {len(m.keyframes)} | {len(m.gaussians)} | {len(m.images)} | {m.length_m:.1f} m | "
              f"{span:.1f} s |")
    print("every file matches its manifest")
    return 0


def _cmd_offboard_run(a) -> int:
    """Loop closure, pose graph, Gaussian adjustment and structure refinement of a flight folder; outputs into --out."""
    from offboard.pipeline import run_offboard
    from onboard.io.trajectory_files import load_trajectory

    if (a.input_log is None) != (a.flight_log is None):
        raise SystemExit("lsg offboard run: --input-log and --flight-log go together (held-out frames and their poses)")
    t0 = time.perf_counter()
    gt = load_trajectory(a.ground_truth) if a.ground_truth else None  # evaluation only, after every stage
    summary = run_offboard(a.flight_dir, a.out, a.overrides, progress=lambda m: print(f"offboard: {m}", flush=True),
                           ground_truth=gt, input_log=a.input_log, flight_log=a.flight_log)
    print(f"offboard: {summary['loops_accepted']} loops, {summary['keyframes']} keyframes optimised in "
          f"{time.perf_counter() - t0:.0f} s -> {a.out} (report.md, trajectory.tum, map.ply, submaps/, refined/)")
    if gt is not None:
        g = summary["ground_truth"]
        print(f"offboard: against the ground truth: ATE {g['ate_before_m']:.3f} m -> {g['ate_after_m']:.3f} m, "
              f"{g['false_loops']} false loops, {g['revisits_with_loop']}/{g['revisits']} revisits with a loop")
    ev = (summary.get("refinement") or {}).get("evaluation")
    if ev and ev["before"]["psnr"] is not None:
        print(f"offboard: held-out PSNR {ev['before']['psnr']:.2f} -> {ev['after']['psnr']:.2f} dB, SSIM "
              f"{ev['before']['ssim']:.3f} -> {ev['after']['ssim']:.3f} ({ev['held_out_views']} views); merged map "
              f"{ev['merged']['psnr']:.2f} dB")
    return 0


def _cmd_view(a) -> int:
    """Serve a Gaussian map (and the trajectory) in the browser until Ctrl-C."""
    from offboard.viewer import map_and_trajectory, serve_map
    from onboard.io.trajectory_files import load_trajectory
    from onboard.splat.ply import load_ply

    ply, trajectory = map_and_trajectory(a.map)
    trajectory = a.trajectory or trajectory
    if not ply.is_file():
        raise SystemExit(f"lsg view: {ply} does not exist (an lsg offboard run folder holds map.ply when refinement "
                         f"ran; its submaps/*.ply open too)")
    gaussians = load_ply(ply)
    poses = load_trajectory(trajectory)[1] if trajectory else None
    server = serve_map(gaussians, poses, a.host, a.port, a.max_gaussians)
    print(f"view: {len(gaussians)} Gaussians from {ply}" + (f", trajectory {trajectory}" if trajectory else "") +
          f"; open http://localhost:{a.port} (Ctrl-C stops)", flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        server.stop()
    return 0


def _cmd_autopilot_check(a) -> int:
    """Wait for the autopilot, send it poses for a few seconds, report whether its EKF fuses them."""
    from onboard.config import load_config
    from tools.autopilot_check import check

    refuse_overridden(a.overrides, {"mavlink.connection": "is given by --connect too: use one of them"})
    cfg = load_config(a.config, [*a.overrides, f"mavlink.connection={a.connect}"])
    result = check(cfg, a.seconds, a.flight, a.timeout, progress=lambda m: print(f"autopilot check: {m}", flush=True))
    for line in result.report():
        print(f"autopilot check: {line}")
    return 0 if result.fused else 2 if result.heartbeat is None else 1


def _cmd_main(a) -> int:
    """The main job: simulated flight -> Zenoh -> onboard process -> MAVLink -> evaluation (tools/main_job.py)."""
    from onboard.config import ConfigError, load_config
    from tools.main_job import format_main_summary, run_main_job

    refuse_overridden(a.overrides, {
        "mavlink.connection": "cannot be overridden in lsg main: it sends the poses to its own stand-in autopilot "
                              "(udpin:127.0.0.1:14550); fly your own with lsg replay + lsg onboard --mavlink",
        "zenoh.listen": "cannot be overridden in lsg main: it links its own processes on tcp/127.0.0.1:7447",
        "zenoh.connect": "cannot be overridden in lsg main: it links its own processes on tcp/127.0.0.1:7447"})
    cfg = load_config(a.config, a.overrides)
    if cfg.sim is None:
        raise ConfigError(f"{a.config} has no sim: section; the main job needs a simulator config")
    summary = run_main_job(cfg, a.config, list(a.overrides), Path(a.out), _Progress)
    print(format_main_summary(summary))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lsg", description="LSG-SLAM tools")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("simulate", help="render a simulated stereo flight into an MCAP log")
    s.add_argument("--config", default=str(DEFAULT_SIM_CONFIG), help="simulator config (default: %(default)s)")
    s.add_argument("-o", "--output", default="runs/sim/flight.mcap")
    s.add_argument("--no-depth", action="store_true", help="do not record ground-truth depth")
    s.add_argument("overrides", nargs="*", metavar="key.sub=value")
    s.set_defaults(func=_cmd_simulate)

    c = sub.add_parser("convert", help="convert between MCAP logs, KITTI and EuRoC folders")
    c.add_argument("src")
    c.add_argument("dst")
    c.add_argument("--to", required=True, choices=("mcap", "kitti", "euroc"))
    c.add_argument("--from", dest="src_kind", default="auto", choices=("auto", "mcap", "kitti", "euroc"))
    c.add_argument("--sequence", default="00", help="KITTI sequence number")
    c.add_argument("--color", action="store_true", help="KITTI source: read the color cameras 2/3")
    c.add_argument("--image-format", default="png", choices=("png", "raw"), help="MCAP target images")
    c.set_defaults(func=_cmd_convert)

    r = sub.add_parser("replay", help="publish a recorded flight as stereo frames on Zenoh")
    r.add_argument("src", help="an .mcap log, a KITTI or a EuRoC folder")
    r.add_argument("--rate", type=float, default=1.0, help="1 = real time, 0 = as fast as possible")
    r.add_argument("--prefix", default="drone")
    r.add_argument("--mode", default="peer", choices=("peer", "client"))
    r.add_argument("--connect", action="append", default=[], help="Zenoh endpoint, e.g. tcp/127.0.0.1:7447")
    r.add_argument("--listen", action="append", default=[])
    r.add_argument("--encoding", default="raw", choices=("raw", "png"))
    r.add_argument("--no-shared-memory", action="store_true",
                   help="frames over the socket even to a subscriber on this computer (zenoh.shared_memory: false)")
    r.add_argument("--realtime-priority", type=int, metavar="N",
                   help="SCHED_FIFO priority of Zenoh's threads and, in real time, of the wait for each frame and "
                        "its put (default: zenoh.realtime_priority's default; 0: normal scheduling)")
    r.add_argument("--wait-for-subscriber", type=float, default=0.0, metavar="S",
                   help="wait up to S seconds for a subscriber before the first frame (0: publish at once)")
    r.add_argument("--published", metavar="FILE.jsonl",
                   help="write each frame's stamp and the wall-clock time it was published (latency measurements)")
    r.set_defaults(func=_cmd_replay)

    e = sub.add_parser("evaluate", help="ATE / RPE / KITTI metric of a trajectory, report with plot")
    e.add_argument("estimate")
    e.add_argument("--gt", required=True, help="ground truth: TUM, KITTI, EuRoC csv or an .mcap log")
    e.add_argument("--est-format", default="auto", choices=("auto", "tum", "kitti", "euroc", "mcap"))
    e.add_argument("--gt-format", default="auto", choices=("auto", "tum", "kitti", "euroc", "mcap"))
    e.add_argument("--est-times", help="KITTI times.txt for a KITTI-format estimate")
    e.add_argument("--gt-times", help="KITTI times.txt for a KITTI-format ground truth")
    e.add_argument("--align", default="se3", choices=("se3", "sim3", "none"))
    e.add_argument("--out", default="runs/eval")
    e.add_argument("--name")
    e.set_defaults(func=_cmd_evaluate)

    o = sub.add_parser("odometry", help="stereo odometry over a sequence: TUM + KITTI trajectory, report")
    o.add_argument("sequence", help="a KITTI folder, a EuRoC folder, an .mcap log, or 'sim' (render the "
                                    "config's simulated flight)")
    o.add_argument("--config", default=str(DEFAULT_SIM_CONFIG), help="rig + front-end config (default: %(default)s)")
    o.add_argument("--kind", default="auto", choices=("auto", "mcap", "kitti", "euroc"))
    o.add_argument("--kitti-sequence", default="00")
    o.add_argument("--frames", type=int, help="only the first N frames")
    o.add_argument("--out", default="runs/odometry")
    o.add_argument("overrides", nargs="*", metavar="key.sub=value")
    o.set_defaults(func=_cmd_odometry)

    b = sub.add_parser("onboard", help="the onboard process: frames from Zenoh, poses to MAVLink (until SIGINT/SIGTERM)")
    b.add_argument("--config", default=str(DEFAULT_SIM_CONFIG), help="rig + front-end config (default: %(default)s)")
    b.add_argument("--listen", action="append", default=[], help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447")
    b.add_argument("--connect", action="append", default=[], help="Zenoh endpoint to connect to")
    b.add_argument("--mavlink", help="pymavlink connection (default: the config's mavlink.connection)")
    b.add_argument("--log", help="flight log (.mcap) of what the process publishes")
    b.add_argument("--flight-dir", help="flight folder the closed submaps are written to (and uploaded from); one that "
                                        "holds a flight already is resumed (a new segment)")
    b.add_argument("--print-every", type=float, default=5.0, help="seconds between status lines")
    b.add_argument("overrides", nargs="*", metavar="key.sub=value")
    b.set_defaults(func=_cmd_onboard)

    g = sub.add_parser("offboard", help="ground station: receive, check and optimise flight folders")
    gsub = g.add_subparsers(dest="offboard_command", required=True)
    gr = gsub.add_parser("receive", help="fetch the drone's closed submaps over Zenoh into a flight folder "
                                         "(resumes where it stopped)")
    gr.add_argument("--connect", action="append", default=[], help="Zenoh endpoint of the drone, e.g. "
                                                                    "tcp/192.168.1.10:7447")
    gr.add_argument("--listen", action="append", default=[])
    gr.add_argument("--mode", default="peer", choices=("peer", "client"))
    gr.add_argument("--prefix", default="drone", help="the vehicle's key prefix (zenoh.prefix)")
    gr.add_argument("--out", required=True, help="flight folder to receive into")
    gr.add_argument("--chunk-kb", type=int, default=256)
    gr.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for each answer")
    gr.add_argument("--retry", type=float, default=2.0, help="seconds between tries while the link is down")
    gr.add_argument("--give-up", type=float, help="exit 1 after this many seconds without an answer")
    gr.add_argument("--forever", action="store_true", help="keep receiving after the flight is complete")
    gr.set_defaults(func=_cmd_offboard_receive)
    gc = gsub.add_parser("check", help="validate a flight folder (every checksum, count and shape) and list it")
    gc.add_argument("flight_dir")
    gc.set_defaults(func=_cmd_offboard_check)
    gx = gsub.add_parser("run", help="loop closure (place recognition, verification, registration), GTSAM pose graph, "
                                     "Gaussian adjustment and structure refinement of a flight folder; the merged map")
    gx.add_argument("flight_dir")
    gx.add_argument("--out", required=True, help="output folder (trajectory, map.ply, corrected and refined submaps, "
                                                 "loops.csv, report)")
    gx.add_argument("--ground-truth", help="a trajectory (TUM, KITTI, EuRoC or an .mcap log) to evaluate against, "
                                           "after every stage has run")
    gx.add_argument("--input-log", help="evaluation: the flight's input .mcap log (held-out frames for PSNR / SSIM)")
    gx.add_argument("--flight-log", help="evaluation: the onboard flight log (.mcap) of that flight (their poses)")
    gx.add_argument("overrides", nargs="*", metavar="key.sub=value", help="on the flight's own config")
    gx.set_defaults(func=_cmd_offboard_run)

    v = sub.add_parser("view", help="show a Gaussian map (3DGS PLY, or an lsg offboard run folder) in the browser")
    v.add_argument("map", help="a .ply, or an lsg offboard run output folder (map.ply + trajectory.tum)")
    v.add_argument("--trajectory", help="a trajectory to draw (TUM, KITTI, EuRoC)")
    v.add_argument("--host", default="0.0.0.0")
    v.add_argument("--port", type=int, default=8080)
    v.add_argument("--max-gaussians", type=int, default=2_000_000, help="show the most opaque N (browser memory)")
    v.set_defaults(func=_cmd_view)

    ap = sub.add_parser("autopilot", help="the link to the autopilot")
    apsub = ap.add_subparsers(dest="autopilot_command", required=True)
    ac = apsub.add_parser("check", help="send poses to the autopilot for a few seconds and report whether its EKF "
                                        "fuses them (exit 0 fused, 1 not fused, 2 no autopilot)")
    ac.add_argument("--connect", required=True, help="pymavlink connection, e.g. /dev/ttyTHS1,921600 or "
                                                     "udpout:127.0.0.1:14550")
    ac.add_argument("--config", default=str(DEFAULT_SIM_CONFIG), help="rig (mounting) and mavlink settings")
    ac.add_argument("--seconds", type=float, default=10.0, help="how long to send poses")
    ac.add_argument("--flight", help="an .mcap log whose ground-truth poses are sent (default: a stationary pose)")
    ac.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the autopilot's HEARTBEAT")
    ac.add_argument("overrides", nargs="*", metavar="key.sub=value")
    ac.set_defaults(func=_cmd_autopilot_check)

    m = sub.add_parser("main", help="the main job (see README)")
    m.add_argument("--config", default=str(DEFAULT_SIM_CONFIG))
    m.add_argument("--out", default="runs/main")
    m.add_argument("overrides", nargs="*", metavar="key.sub=value")
    m.set_defaults(func=_cmd_main)
    return p


def main(argv: list[str] | None = None) -> int:
    from onboard.errors import InputError

    parser = build_parser()
    # key.sub=value overrides may follow the options even after a positional (argparse leaves them over then)
    args, extra = parser.parse_known_args(argv)
    if extra:
        if not hasattr(args, "overrides") or any(e.startswith("-") or "=" not in e for e in extra):
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
        args.overrides = [*args.overrides, *extra]
    try:
        return args.func(args)
    except InputError as e:  # the user's input (anything else is a bug: its traceback is kept)
        print(f"lsg {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"lsg {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
