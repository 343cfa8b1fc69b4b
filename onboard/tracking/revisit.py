"""How much of a keyframe's view the map holds from an earlier pass over the same ground.

A Gaussian is of an *earlier pass* when the mapping keyframe that seeded it lies at least ``min_keyframes`` mapping
keyframes back and the path flown since is more than ``path_ratio`` times the straight distance between the two
cameras: the drone went away and came back (circling a room, a street driven again), rather than flying on past what
it saw ahead (where the path since is about the straight distance). Such Gaussians were fitted at poses whose errors
are not the current pose's, so the render loss alone pulls the pose onto them; seen only from the last few
keyframes, the map carries their error and the warp loss's feature matches are the better constraint
(``tools/bench/README.md``, Gaussian map).
"""

from __future__ import annotations

import numpy as np
import torch

from ..geometry.camera import PinholeIntrinsics
from ..splat.gaussians import GaussianMap
from ..splat.render import render_values


def earlier_pass_keyframes(positions: np.ndarray, current: np.ndarray, min_keyframes: int,
                           path_ratio: float) -> np.ndarray:
    """(K,) bool: which of K keyframes, camera centers positions (K, 3) in flight order (world frame, m), are of an
    earlier pass seen from the camera center current (3,), the keyframe after the last of them."""
    positions = np.asarray(positions, np.float64).reshape(-1, 3)
    if len(positions) == 0:
        return np.zeros(0, bool)
    route = np.vstack([positions, np.asarray(current, np.float64).reshape(1, 3)])
    steps = np.linalg.norm(np.diff(route, axis=0), axis=1)
    path_since = np.cumsum(steps[::-1])[::-1]  # keyframe j -> current along the keyframes
    straight = np.linalg.norm(positions - route[-1], axis=1)
    back = len(positions) - np.arange(len(positions))
    return (back >= min_keyframes) & (path_since > path_ratio * straight)


def earlier_pass_share(gaussians: GaussianMap, earlier: torch.Tensor, camera: PinholeIntrinsics,
                       T_world_cam: np.ndarray, backend: str = "auto") -> float:
    """Share in [0, 1] of the silhouette rendered from T_world_cam (4, 4) that Gaussians flagged in earlier (N,) bool
    make up (0 for an empty map or view)."""
    if len(gaussians) == 0 or not bool(earlier.any()):
        return 0.0
    out = render_values(gaussians, earlier, camera, T_world_cam, backend)
    silhouette = float(out.silhouette.sum())
    return 0.0 if silhouette <= 0 else min(1.0, float(out.color[..., 0].sum()) / silhouette)
