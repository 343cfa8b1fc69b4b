"""The stereo flight simulator: renders rectified stereo pairs, ground-truth depth and poses of a
procedural textured world along a trajectory, as a :class:`StereoSequence`, and records MCAP logs."""
from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Iterator, Optional

import numpy as np

from onboard.config import Config, ConfigError
from onboard.geometry.se3 import interpolate_poses
from onboard.io.frames import StereoFrame, StereoSequence
from onboard.io.mcap_log import McapLogWriter

from .sensor import exposure_gain, to_camera_image
from .textures import load_atlas
from .trajectories import simulated_trajectory
from .world import World
from .worlds import build_indoor, build_urban


class StereoSimulator(StereoSequence):
    """Simulated stereo sequence of ``cfg.sim`` seen by ``cfg.rig``; deterministic for ``cfg.sim.seed``."""

    def __init__(self, cfg: Config):
        super().__init__()
        if cfg.sim is None:
            raise ConfigError(f"{cfg.source}: no 'sim' section: not a simulator config")
        self.cfg = cfg
        self.calibration = cfg.rig.calibration
        self.channels = cfg.rig.channels
        self.stamps_ns, self.poses, path = simulated_trajectory(cfg)
        atlas = load_atlas()
        if cfg.sim.world == "urban":
            height = cfg.sim.trajectory.camera_height_m if cfg.sim.trajectory.kind == "file" \
                else cfg.sim.trajectory.altitude_m
            self.world: World = build_urban(path, height, atlas, cfg.sim.seed)
        else:
            self.world = build_indoor(path, atlas, cfg.sim.seed)

    def __len__(self) -> int:
        return len(self.stamps_ns)

    def _render_pair(self, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        intr = self.calibration.intrinsics
        left, depth = self.world.render(T_world_cam, intr)
        right, _ = self.world.render(T_world_cam @ self.calibration.T_left_right, intr)
        return left, right, depth

    def frame(self, i: int) -> StereoFrame:
        """Render frame ``i`` (images, ground-truth depth of the left image and pose)."""
        fx = self.cfg.sim.sensor
        T = self.poses[i]
        left, right, depth = self._render_pair(T)
        if fx.motion_blur_samples > 1 and fx.exposure_time_s > 0:
            # Average sub-frame renders over the exposure, which ends at the frame's stamp.
            s = self.stamps_ns
            t_lo = max(int(s[i] - fx.exposure_time_s * 1e9), int(s[0]))
            sub = np.linspace(t_lo, s[i], fx.motion_blur_samples).astype(np.int64)[:-1]
            for Ts in interpolate_poses(s, self.poses, sub):
                l2, r2, _ = self._render_pair(Ts)
                left += l2
                right += r2
            left /= fx.motion_blur_samples
            right /= fx.motion_blur_samples
        gain = exposure_gain(i, fx.exposure_variation, self.cfg.sim.seed)
        rng = np.random.default_rng([self.cfg.sim.seed, i])
        return StereoFrame(i, int(self.stamps_ns[i]), to_camera_image(left, self.channels, gain, fx, rng),
                           to_camera_image(right, self.channels, gain, fx, rng), self.calibration,
                           T.copy(), depth)

    def __iter__(self) -> Iterator[StereoFrame]:
        for i in range(len(self)):
            yield self.frame(i)


def record_simulation(cfg: Config, out: str | Path, with_depth: bool = True,
                      progress: Optional[Callable[[int, int, float], None]] = None) -> dict:
    """Render the configured flight into an MCAP log; returns a summary (frames, seconds, path)."""
    t_start = time.perf_counter()
    sim = StereoSimulator(cfg)
    t_built = time.perf_counter()
    meta = {"generator": "lsg-slam simulator", "world": cfg.sim.world, "seed": str(cfg.sim.seed),
            "rig": cfg.rig.name, "config": str(cfg.source)}
    with McapLogWriter(out, image_format=cfg.sim.image_format, metadata=meta) as log:
        for frame in sim:
            if not with_depth:
                frame.depth = None
            log.write(frame)
            if progress is not None:
                progress(frame.index + 1, len(sim), time.perf_counter() - t_built)
    t_end = time.perf_counter()
    return {"path": str(out), "frames": len(sim), "world_build_s": t_built - t_start,
            "render_s": t_end - t_built, "fps": len(sim) / max(t_end - t_built, 1e-9)}
