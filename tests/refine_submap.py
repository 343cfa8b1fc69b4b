"""A small simulated submap for the refinement tests: the indoor room along the simulator's procedural loop at
160x120, a keyframe every 4th frame (the ground-truth poses), Gaussians seeded from the rendered depth as the onboard
mapping seeds them; the frames between keyframes are the held-out views."""
from __future__ import annotations

import numpy as np
import torch

from onboard.config import MappingConfig, load_config
from onboard.mapping.seeding import seed_gaussians
from onboard.mapping.view import MappingView
from onboard.splat.gaussians import GaussianMap
from onboard.submap.format import Submap, encode_image
from onboard.submap.keyframes import KeyframeDatabase, KeyframeEntry
from tools.sim.simulator import StereoSimulator

from .conftest import REPO
from .loop_flight import _record

FRAMES = 25
KEYFRAME_STEP = 4
RIG = ["rig.width=160", "rig.height=120", "rig.fx=100.0", "rig.fy=100.0", "rig.cx=79.5", "rig.cy=59.5"]


def refine_config(*extra: str):
    return load_config(REPO / "configs" / "sim_indoor.yaml",
                       [*RIG, "sim.trajectory.kind=loop", "sim.trajectory.size_m=4.0", "sim.trajectory.speed_mps=1.0",
                        "sim.trajectory.altitude_m=1.5", f"sim.trajectory.num_frames={FRAMES}",
                        "sim.sensor.noise_sigma=0.0", "store.upload=false", *extra])


def build_submap(submap_id: int = 0, first: int = 0, frames: int = FRAMES) -> dict:
    """{'submap': a Submap of the keyframes first, first + 4, ... (< first + frames), 'held_out': [(image (h, w, 3)
    uint8, T_world_cam)] of the frames between, 'cfg': the config}."""
    cfg = refine_config()
    sim = StereoSimulator(cfg)
    intr = cfg.rig.calibration.intrinsics
    mapping = MappingConfig()
    entries, images, maps, held_out = [], {}, [], []
    for i in range(first, first + frames):
        frame = sim.frame(i)
        image = frame.left if frame.left.ndim == 3 else np.repeat(frame.left[:, :, None], 3, axis=2)
        if (i - first) % KEYFRAME_STEP:
            held_out.append((image, frame.T_world_cam))
            continue
        view = MappingView.from_record(_record(frame, frame.T_world_cam, image), intr, 1.0, 20.0)
        maps.append(seed_gaussians(view, None, mapping))
        maps[-1].keyframe_ids[:] = frame.index
        entries.append(KeyframeEntry(frame.index, frame.stamp_ns, frame.T_world_cam, frame.T_world_cam, np.eye(4),
                                     1.0, True, np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float16),
                                     np.zeros((0, 3), np.float32)))
        images[frame.index] = encode_image(image)
    params = [torch.cat([getattr(m, n).detach() for m in maps]).requires_grad_(True)
              for n in ("means", "log_scales", "quats", "colors", "logit_opacities")]
    g = GaussianMap(*params, torch.cat([m.keyframe_ids for m in maps]))
    return {"submap": Submap(submap_id, g, KeyframeDatabase.from_entries(entries), images), "held_out": held_out,
            "cfg": cfg}
