"""A small simulated flight folder with a revisit, for the offboard loop-closure tests: the urban world around the
simulator's procedural loop (a 20 m rounded square, 5 m/s at 10 Hz: one lap in ~14 s, driven a little more than
once), 320x240; a mapping keyframe every 9 frames (the 17th, frame 144, is back at the start), three per submap
with shared boundary keyframes; the poses the drone "kept" are the ground truth with a growing yaw and position drift;
features from ALIKED on the rendered image, depth and Gaussians from the rendered depth."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from onboard.config import FeatureConfig, MappingConfig, load_config
from onboard.frontend.features import AlikedExtractor
from onboard.geometry.se3 import inverse, make_pose, so3_exp
from onboard.mapping.seeding import seed_gaussians
from onboard.mapping.view import MappingView
from onboard.splat import GaussianMap
from onboard.submap.format import Submap, encode_image
from onboard.submap.keyframes import KeyframeDatabase, KeyframeEntry
from onboard.submap.store import SubmapStore, open_flight
from tools.sim.simulator import StereoSimulator

from .conftest import REPO

KEYFRAME_STEP = 9
KEYFRAMES = 18
PER_SUBMAP = 3
RIG = ["rig.width=320", "rig.height=240", "rig.fx=200.0", "rig.fy=200.0", "rig.cx=159.5", "rig.cy=119.5"]


def loop_config(*extra: str):
    return load_config(REPO / "configs" / "sim_urban.yaml",
                       [*RIG, "sim.trajectory.kind=loop", "sim.trajectory.size_m=20.0", "sim.trajectory.speed_mps=5.0",
                        f"sim.trajectory.num_frames={KEYFRAME_STEP * KEYFRAMES}", "sim.sensor.noise_sigma=0.0",
                        "store.upload=false", *extra])


def drift(k: int) -> np.ndarray:
    """The world-frame error of keyframe k's kept pose (keyframes ~4.5 m apart): 0.15 deg of yaw and 0.06 m per
    keyframe (~0.03 deg and 1.3 % per meter)."""
    return make_pose(so3_exp([0.0, 0.0, np.radians(0.15 * k)]), [0.06 * k, 0.02 * k, 0.0])


def build_loop_flight(flight_dir: Path, cfg=None) -> dict:
    """Writes the flight folder; returns {'ground_truth': (stamps, poses) of the keyframes, 'cfg': cfg}."""
    cfg = cfg or loop_config()
    sim = StereoSimulator(cfg)
    intr = cfg.rig.calibration.intrinsics
    extractor = AlikedExtractor(FeatureConfig())
    mapping = MappingConfig()
    open_flight(flight_dir, cfg)
    store = SubmapStore(flight_dir, cfg.store)
    entries, images, gaussians, gt_stamps, gt_poses = [], {}, [], [], []
    previous = None
    submap_id = 0
    for k in range(KEYFRAMES):
        frame = sim.frame(k * KEYFRAME_STEP)
        T_kept = drift(k) @ frame.T_world_cam
        feats = extractor.extract(frame.left)
        uv = np.round(feats.keypoints).astype(int)
        d = frame.depth[uv[:, 1], uv[:, 0]]
        rows = np.nonzero((d > 0) & (d < 40))[0]
        points = intr.unproject(feats.keypoints[rows].astype(np.float64), d[rows])
        edge = np.eye(4) if previous is None else inverse(previous) @ T_kept
        entry = KeyframeEntry(frame.index, frame.stamp_ns, T_kept, T_kept, edge, 0.0 if previous is None else 0.9,
                              True, feats.keypoints[rows].astype(np.float32),
                              feats.descriptors[rows].astype(np.float16), points.astype(np.float32))
        image = frame.left if frame.left.ndim == 3 else np.repeat(frame.left[:, :, None], 3, axis=2)
        view = MappingView.from_record(_record(frame, T_kept, image), intr, 0.5, 40.0)
        gaussians.append(seed_gaussians(view, None, mapping))
        entries.append(entry)
        images[frame.index] = encode_image(np.asarray(frame.left, np.uint8))
        gt_stamps.append(frame.stamp_ns)
        gt_poses.append(frame.T_world_cam)
        previous = T_kept
        if len(entries) == PER_SUBMAP or k == KEYFRAMES - 1:
            g = _concat(gaussians)
            store.write(Submap(submap_id, g, KeyframeDatabase.from_entries(entries), dict(images),
                               length_m=float(sum(np.linalg.norm(e.edge_T[:3, 3]) for e in entries[1:]))))
            submap_id += 1
            # the next submap starts from the same keyframe (its boundary keyframe), seeded afresh from it
            entries, images, gaussians = [entry], {frame.index: images[frame.index]}, [gaussians[-1]]
    store.finish()
    return {"ground_truth": (np.array(gt_stamps, np.int64), np.array(gt_poses)), "cfg": cfg}


def _record(frame, T_world_cam, image):
    from onboard.frontend.features import Features
    from onboard.frontend.keyframe_record import KeyframeRecord

    none = Features(np.zeros((0, 2), np.float32), np.zeros(0, np.float32), np.zeros((0, 128), np.float32),
                    (image.shape[1], image.shape[0]))
    return KeyframeRecord(frame.index, frame.stamp_ns, 0, T_world_cam, image, frame.depth.astype(np.float32), none,
                          np.zeros((0, 3)))


def _concat(maps: list[GaussianMap]) -> GaussianMap:
    first = maps[0]
    params = [torch.cat([getattr(m, name).detach() for m in maps]) for name in
              ("means", "log_scales", "quats", "colors", "logit_opacities")]
    return GaussianMap(*params, torch.cat([m.keyframe_ids for m in maps])) if len(maps) > 1 else first
