"""A known Gaussian scene for the tracking and mapping tests: a textured wall 3 m in front of the camera and a
textured box 2.2 m away in front of part of it, rendered into mapping views (color + depth) at chosen poses."""
from __future__ import annotations

import numpy as np
import torch

from onboard.frontend.features import Features
from onboard.frontend.keyframe_record import KeyframeRecord
from onboard.geometry.camera import PinholeIntrinsics
from onboard.geometry.se3 import make_pose, so3_exp
from onboard.mapping.view import MappingView
from onboard.splat import GaussianMap, render

CAMERA = PinholeIntrinsics(120.0, 120.0, 79.5, 59.5, 160, 120)


def _texture(xy: np.ndarray, seed: int) -> np.ndarray:
    """Smooth random RGB in [0.05, 0.95] at (N, 2) surface coordinates (sums of random sinusoids, 0.3-1.2 m waves)."""
    rng = np.random.default_rng(seed)
    out = np.zeros((len(xy), 3))
    for c in range(3):
        for _ in range(6):
            k = rng.uniform(2 * np.pi / 1.2, 2 * np.pi / 0.3, 2) * rng.choice([-1, 1], 2)
            out[:, c] += np.sin(xy @ k + rng.uniform(0, 2 * np.pi))
    return 0.5 + 0.45 * np.tanh(out / 3)


def textured_scene(spacing: float = 0.06) -> GaussianMap:
    """The wall (z = 3 m, 5 x 4 m) and the box face (z = 2.2 m, 1 x 1 m), isotropic, float32."""
    x, y = np.meshgrid(np.arange(-2.5, 2.5, spacing), np.arange(-2.0, 2.0, spacing))
    wall = np.stack([x.ravel(), y.ravel(), np.full(x.size, 3.0)], axis=1)
    bx, by = np.meshgrid(np.arange(-0.9, 0.1, spacing), np.arange(-0.6, 0.4, spacing))
    box = np.stack([bx.ravel(), by.ravel(), np.full(bx.size, 2.2)], axis=1)
    means = np.vstack([wall, box])
    colors = np.vstack([_texture(wall[:, :2], 1), _texture(box[:, :2], 2)])
    n = len(means)
    return GaussianMap.create(means, np.full(n, spacing * 0.8), colors, np.full(n, 0.95), isotropic=True)


def pose(tx=0.0, ty=0.0, tz=0.0, rx=0.0, ry=0.0, rz=0.0) -> np.ndarray:
    """T_world_cam from a translation (m) and a rotation vector (degrees)."""
    return make_pose(so3_exp(np.radians([rx, ry, rz])), np.array([tx, ty, tz]))


def rendered_record(scene: GaussianMap, T_world_cam: np.ndarray, index: int, camera=CAMERA) -> KeyframeRecord:
    """A keyframe record whose image and stereo depth are the scene's render at ``T_world_cam`` (no keypoints)."""
    with torch.no_grad():
        out = render(scene, camera, T_world_cam)
    sil = out.silhouette.numpy()
    depth = np.where(sil > 0.5, out.depth.numpy() / np.maximum(sil, 1e-6), 0.0).astype(np.float32)
    image = (np.clip(out.color.numpy(), 0, 1) * 255).round().astype(np.uint8)
    no_keypoints = Features(np.zeros((0, 2), np.float32), np.zeros(0, np.float32), np.zeros((0, 128), np.float32),
                            (camera.width, camera.height))
    return KeyframeRecord(index, index * 50_000_000, 0, T_world_cam, image, depth, no_keypoints, np.zeros((0, 3)))


def rendered_view(scene: GaussianMap, T_world_cam: np.ndarray, index: int = 0, camera=CAMERA) -> MappingView:
    return MappingView.from_record(rendered_record(scene, T_world_cam, index, camera), camera, 1.0, 30.0)
