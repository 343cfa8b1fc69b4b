"""The keyframes a mapping step optimises over: those that see most of the newest keyframe's points, plus random
older ones (so that the map does not forget what the recent window stopped seeing)."""

from __future__ import annotations

import numpy as np

from ..geometry.se3 import inverse, transform_points
from .view import MappingView


def overlap(points_world: np.ndarray, view: MappingView) -> int:
    """How many of the world points (P, 3) project inside ``view``'s image, in front of it."""
    p = transform_points(inverse(view.T_world_cam), points_world)
    front = p[:, 2] > 0.1
    uv = view.camera.project(p[front])
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < view.camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < view.camera.height)
    return int(inside.sum())


def select_window(newest: MappingView, older: list[MappingView], n_overlap: int, n_random: int,
                  rng: np.random.Generator) -> list[MappingView]:
    """``newest``, the ``n_overlap`` of ``older`` that see most of its points (at least one), and ``n_random``
    others chosen at random."""
    points = newest.points_world()
    counts = np.array([overlap(points, v) for v in older], dtype=int)
    ranked = [i for i in np.argsort(-counts, kind="stable") if counts[i] > 0][:n_overlap]
    rest = [i for i in range(len(older)) if i not in set(ranked)]
    extra = list(rng.choice(rest, size=min(n_random, len(rest)), replace=False)) if rest else []
    return [newest] + [older[i] for i in ranked + extra]
