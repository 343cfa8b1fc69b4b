"""The Gaussian map beside the odometry, on the two simulated flights (2 cores), in one run per flight:

- urban: along the real KITTI 00 ground truth, first 1000 frames, 640x480 RGB, 10 Hz;
- indoor: along the real EuRoC V1_02 ground truth, the whole flight (1660 frames), 640x480 gray, 20 Hz.

One odometry run per flight (keyframes in line, ``odometry.async_keyframes=false``) feeds the Gaussian SLAM in line
(``gs.live=false``: deterministic for ``gs.seed``), so that "odometry alone" and "with the map" see the same
odometry. The tracking ablation (prior only / + render / + warp / + both, as the paper's table) runs three Gaussian
SLAMs side by side over the first ``--ablation-frames`` of each flight (default: 150 urban, 200 indoor).

Prints: ATE RMSE (SE(3)-aligned) of the mapping keyframes (odometry vs GS-tracked) and of every frame's pose (the
MAVLink stream, with and without the correction); the ablation; PSNR / SSIM of held-out frames (every 7th frame but every
35th, not keyframes, at most 30: posed by the corrected odometry, then tracked against its map (below) with the color
loss; masked by silhouette > 0.99); the error of each step between consecutive mapping keyframes (RPE, odometry vs
GS-tracked) and how far tracking moved the poses from their prior; CPU time per mapping keyframe and Gaussians. By
default the map is one submap (``submap.length_m`` 10^6): the held-out frames are rendered against the whole flight's
map. With ``--submaps`` the flight's configured submaps are kept, as onboard (tracking and mapping on the active
submap only), and each held-out frame is rendered against the submap it was flown in.
Writes runs/bench_slam/<flight>/: gaussians.ply (with --submaps: the last submap's), keyframes.tum, renders (render |
real) and summary.json.

    python -m tools.bench.slam [--frames N] [--ablation-frames N] [--flights urban indoor] [--submaps]
"""
from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from offboard.evaluation.image_metrics import psnr, ssim
from offboard.evaluation.trajectory_metrics import associate_and_align, ate, rpe
from onboard.config import Config, load_config
from onboard.frontend.features import Features
from onboard.frontend.keyframe_record import KeyframeRecord
from onboard.frontend.odometry import StereoOdometry
from onboard.geometry.se3 import inverse
from onboard.io.trajectory_files import write_tum
from onboard.mapping.view import MappingView
from onboard.pipeline import PoseCorrection
from onboard.slam.live import InlineMapping
from onboard.slam.selection import MappingKeyframeSelector
from onboard.splat.gaussians import GaussianMap
from onboard.splat.ply import save_ply
from onboard.splat.render import render
from onboard.tracking.gs_tracker import track
from tools.sim.simulator import StereoSimulator

REPO = Path(__file__).resolve().parents[2]
FLIGHTS = {"urban": ("sim_urban.yaml", 1000, 150), "indoor": ("sim_indoor.yaml", 1660, 200)}
VARIANTS = {"render + warp": [], "render only": ["tracking.warp_loss=false"], "warp only": ["tracking.render_loss=false"]}
HELD_OUT_EVERY, HELD_OUT_MAX = 7, 30  # frames 7, 14, 21, 28, 42, ... (not keyframes), at most 30


@dataclass
class Variant:
    name: str
    cfg: Config
    mapping: InlineMapping
    correction: PoseCorrection
    until_frame: int
    frames: list = field(default_factory=list)  # (stamp_ns, corrected T_world_cam)


_NO_KEYPOINTS = (np.zeros((0, 2), np.float32), np.zeros(0, np.float32), np.zeros((0, 128), np.float32), (0, 0))


def _ate(stamps, poses, gt) -> float:
    """ATE RMSE (m) after SE(3) alignment; NaN for fewer than 3 poses."""
    if len(stamps) < 3:
        return float("nan")
    return ate(associate_and_align((np.asarray(stamps), np.stack(poses)), gt))["rmse"]


def _rpe_step(stamps, poses, gt) -> dict:
    """Mean relative pose error between consecutive mapping keyframes: {'m': translation, 'deg': rotation}."""
    if len(stamps) < 3:
        return {"m": float("nan"), "deg": float("nan")}
    r = rpe(associate_and_align((np.asarray(stamps), np.stack(poses)), gt, align="none"), delta=1)
    return {"m": r["translation_m"]["mean"], "deg": r["rotation_deg"]["mean"]}


def _correction_sizes(outcomes) -> dict:
    """Median / 90th percentile / largest distance (m) of the tracked poses from their start (the prior)."""
    d = [float(np.linalg.norm((inverse(o.T_prior) @ o.T_world_cam)[:3, 3])) for o in outcomes if o.tracked]
    if not d:
        return {"median": float("nan"), "p90": float("nan"), "max": float("nan")}
    return {"median": float(np.median(d)), "p90": float(np.percentile(d, 90)), "max": float(max(d))}


def run_flight(name: str, config: str, frames: int, ablation_frames: int, out: Path, extra: list[str],
               submaps: bool = False) -> dict:
    base = [f"sim.trajectory.num_frames={frames}", "odometry.async_keyframes=false", "gs.live=false",
            *([] if submaps else ["submap.length_m=1e6"]), *extra]
    cfg = load_config(REPO / "configs" / config, base)
    sim = StereoSimulator(cfg)
    selector = MappingKeyframeSelector(cfg.gs.keyframe_translation_m, cfg.gs.keyframe_rotation_deg)
    variants: list[Variant] = []
    held_out: list[tuple[KeyframeRecord, np.ndarray, int]] = []  # (frame, corrected pose, its submap's id)
    closed: dict[int, GaussianMap] = {}  # the full run's closed submaps by id

    def on_keyframe(record: KeyframeRecord) -> None:
        if selector.select(record.T_world_cam, record.reset_counter):
            for v in variants:
                if record.index < v.until_frame:
                    v.mapping.submit(record)
            return

    odometry = None
    gt_stamps, gt_poses, odo_frames = [], [], []
    for i, frame in enumerate(sim):
        if odometry is None:
            odometry = StereoOdometry(cfg, calibration=frame.calibration, initial_pose=frame.T_world_cam,
                                      keyframe_sink=on_keyframe)
            for vname, extra in VARIANTS.items():
                vcfg = load_config(REPO / "configs" / config, base + extra)
                until = frames if vname == "render + warp" else ablation_frames
                variants.append(Variant(vname, vcfg, InlineMapping(vcfg, frame.calibration,
                                                                   odometry.matcher if vcfg.tracking.warp_loss else None),
                                        PoseCorrection(vcfg.gs.max_correction_m), until))
            variants[0].mapping.slam.on_submap = lambda m: closed.__setitem__(m.submap_id, m.gaussians)
        r = odometry.process(frame)
        gt_stamps.append(frame.stamp_ns)
        gt_poses.append(frame.T_world_cam)
        if r.posed:
            odo_frames.append((r.stamp_ns, r.T_world_cam))
        if r.posed and not r.is_keyframe and i % HELD_OUT_EVERY == 0 and i % (HELD_OUT_EVERY * 5) and \
                len(held_out) < HELD_OUT_MAX:
            held_out.append((frame, variants[0].correction, -1))
        for v in variants:
            for outcome in v.mapping.take_outcomes():
                v.correction.apply(outcome, r.T_world_cam)
            if r.posed and frame.index < v.until_frame:
                v.frames.append((r.stamp_ns, v.correction(r.T_world_cam)))
        if held_out and held_out[-1][0] is frame:  # posed with the correction of this frame's time
            held_out[-1] = (frame, variants[0].correction(r.T_world_cam), variants[0].mapping.slam.submap.submap_id)
        if i % 50 == 0:
            m = variants[0].mapping.status()
            print(f"  {name}: frame {i}/{len(sim)}, mapping keyframes {m['processed']}, Gaussians {m['gaussians']}",
                  flush=True)
    odometry.close()
    gt = (np.array(gt_stamps), np.stack(gt_poses))
    return summarise(name, variants, odo_frames, held_out, closed, gt, out, ablation_frames)


def summarise(name, variants, odo_frames, held_out, closed, gt, out: Path, ablation_frames: int) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    full = variants[0]
    outcomes = full.mapping.slam.outcomes
    kf_stamps = [o.stamp_ns for o in outcomes]
    s = {"flight": name, "frames": len(gt[0]), "mapping_keyframes": len(outcomes),
         "tracked": sum(o.tracked for o in outcomes),
         "rejected": sum(o.rejected for o in outcomes),
         "tracked_by_render_alone": sum(o.tracked and o.revisit_share > full.cfg.tracking.revisit_share
                                        for o in outcomes),
         "reject_reasons": sorted({o.reason for o in outcomes if not o.tracked}),
         "ate_keyframes_odometry_m": _ate(kf_stamps, [o.T_odometry for o in outcomes], gt),
         "ate_keyframes_gs_m": _ate(kf_stamps, [o.T_world_cam for o in outcomes], gt),
         "ate_frames_odometry_m": _ate(*zip(*odo_frames), gt),
         "ate_frames_corrected_m": _ate(*zip(*full.frames), gt),
         "rpe_keyframe_step_odometry": _rpe_step(kf_stamps, [o.T_odometry for o in outcomes], gt),
         "rpe_keyframe_step_gs": _rpe_step(kf_stamps, [o.T_world_cam for o in outcomes], gt),
         "tracking_step_m": _correction_sizes(outcomes)}
    ablation = {}
    early = [o for o in outcomes if o.index < ablation_frames]
    ablation["prior only"] = _ate([o.stamp_ns for o in early], [o.T_odometry for o in early], gt)
    for v in variants:
        vo = [o for o in v.mapping.slam.outcomes if o.index < ablation_frames]
        ablation[v.name] = _ate([o.stamp_ns for o in vo], [o.T_world_cam for o in vo], gt)
    s["ablation_frames"] = ablation_frames
    s["ablation_ate_m"] = ablation
    stages = ("match", "track", "seed", "map")
    s["cpu_s_per_keyframe"] = {k: float(np.mean([o.timings_s.get(k, 0.0) for o in outcomes])) for k in stages}
    s["seeded_per_keyframe"] = float(np.mean([o.seeded for o in outcomes]))
    s["gaussians_final"] = outcomes[-1].gaussians
    s["gaussians_over_time"] = full.mapping.slam.gaussian_counts
    s["submaps"] = len(closed) + 1
    s.update(held_out_quality(full, held_out, closed, out))
    save_ply(full.mapping.slam.mapper.gaussians, out / "gaussians.ply")
    write_tum(out / "keyframes.tum", np.array(kf_stamps, np.int64), np.stack([o.T_world_cam for o in outcomes]))
    (out / "summary.json").write_text(json.dumps(s, indent=2) + "\n")
    return s


def held_out_quality(full: Variant, held_out, closed: dict[int, GaussianMap], out: Path) -> dict:
    """PSNR / SSIM of held-out frames against the submap each was flown in (``closed`` by id, else the active one),
    masked by silhouette; renders beside the real images."""
    slam = full.mapping.slam
    cfg = full.cfg
    track_cfg = cfg.tracking.model_copy(update={"warp_loss": False})
    psnrs, ssims = [], []
    (out / "renders").mkdir(parents=True, exist_ok=True)
    for i, (frame, T, submap_id) in enumerate(held_out):
        gaussians = closed.get(submap_id, slam.mapper.gaussians)
        record = KeyframeRecord(frame.index, frame.stamp_ns, 0, T, np.asarray(frame.left, np.uint8),
                                np.zeros(frame.left.shape[:2], np.float32), Features(*_NO_KEYPOINTS), np.zeros((0, 3)))
        view = MappingView.from_record(record, slam.intrinsics, cfg.gs.render_scale, cfg.mapping.seed_max_depth_m)
        T_tracked = track(gaussians, view, T, None, track_cfg).T_world_cam
        with torch.no_grad():
            r = render(gaussians, view.camera, T_tracked, backend=slam.mapper.backend)
        mask = r.silhouette.numpy() > cfg.tracking.silhouette_threshold
        if mask.sum() < 100:
            continue
        pred = np.clip(r.color.numpy(), 0, 1)
        real = view.image.numpy()
        psnrs.append(psnr(pred, real, mask))
        ssims.append(ssim(pred, real, mask))
        if i % 6 == 0:
            pair = (np.concatenate([pred, real], axis=1) * 255).astype(np.uint8)
            cv2.imwrite(str(out / "renders" / f"frame_{record.index:05d}.png"), cv2.cvtColor(pair, cv2.COLOR_RGB2BGR))
    return {"held_out_frames": len(psnrs), "psnr_db": float(np.mean(psnrs)) if psnrs else None,
            "ssim": float(np.mean(ssims)) if ssims else None}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, help="cap the number of frames of each flight")
    p.add_argument("--ablation-frames", type=int, help="frames of each flight the ablation runs over")
    p.add_argument("--flights", nargs="+", default=list(FLIGHTS), choices=list(FLIGHTS))
    p.add_argument("--submaps", action="store_true", help="keep the configured submaps (default: one map)")
    p.add_argument("overrides", nargs="*", help="config overrides for every run (key=value)")
    a = p.parse_args(argv)
    cv2.setNumThreads(2)
    rows = []
    for name in a.flights:
        config, frames, ablation = FLIGHTS[name]
        n = min(frames, a.frames or frames)
        s = run_flight(name, config, n, min(n, a.ablation_frames or ablation), REPO / "runs" / "bench_slam" / name,
                       a.overrides, a.submaps)
        rows.append(s)
        print(json.dumps({k: v for k, v in s.items() if k != "gaussians_over_time"}), flush=True)
    print("\n| flight | frames | mapping keyframes (tracked / rejected; tracked on a revisit, by render alone) | "
          "keyframe ATE: odometry -> GS | change | "
          "every frame ATE: without -> with correction | held-out PSNR / SSIM (frames) |")
    print("|---|---|---|---|---|---|---|")
    for s in rows:
        change = 100 * (s["ate_keyframes_gs_m"] / s["ate_keyframes_odometry_m"] - 1)
        q = "n/a" if s["psnr_db"] is None else f"{s['psnr_db']:.1f} dB / {s['ssim']:.3f} ({s['held_out_frames']})"
        print(f"| {s['flight']} | {s['frames']} ({s['submaps']} submaps) | {s['mapping_keyframes']} "
              f"({s['tracked']} / {s['rejected']}; {s['tracked_by_render_alone']}) | "
              f"{s['ate_keyframes_odometry_m']:.3f} -> {s['ate_keyframes_gs_m']:.3f} m | {change:+.0f} % | "
              f"{s['ate_frames_odometry_m']:.3f} -> {s['ate_frames_corrected_m']:.3f} m | {q} |")
    print("\n| flight (first frames) | prior only | + render | + warp | + both |")
    print("|---|---|---|---|---|")
    for s in rows:
        ab = s["ablation_ate_m"]
        print(f"| {s['flight']} ({s['ablation_frames']}) | {ab['prior only']:.3f} m | {ab['render only']:.3f} m | "
              f"{ab['warp only']:.3f} m | {ab['render + warp']:.3f} m |")
    print("\n| flight | error per mapping-keyframe step (RPE, mean): odometry -> GS | tracked pose from its prior: "
          "median / p90 / max |")
    print("|---|---|---|")
    for s in rows:
        o, g, c = s["rpe_keyframe_step_odometry"], s["rpe_keyframe_step_gs"], s["tracking_step_m"]
        print(f"| {s['flight']} | {1000 * o['m']:.1f} mm / {o['deg']:.3f} deg -> {1000 * g['m']:.1f} mm / "
              f"{g['deg']:.3f} deg | {1000 * c['median']:.1f} / {1000 * c['p90']:.1f} / {1000 * c['max']:.1f} mm |")
    print("\n| flight | CPU s per mapping keyframe: match / track / seed / map | Gaussians seeded per keyframe | "
          "Gaussians at the end |")
    print("|---|---|---|---|")
    for s in rows:
        c = s["cpu_s_per_keyframe"]
        print(f"| {s['flight']} | {c['match']:.2f} / {c['track']:.2f} / {c['seed']:.2f} / {c['map']:.2f} | "
              f"{s['seeded_per_keyframe']:.0f} | {s['gaussians_final']} |")


if __name__ == "__main__":
    main()
