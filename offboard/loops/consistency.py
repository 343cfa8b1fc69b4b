"""Pairwise consistency of loops (in the spirit of PCM, Mangelson et al. 2018): two loops are consistent when the
cycle they close with the onboard odometry, query a -> match a -> (odometry) match b -> query b -> (odometry) query a,
is near identity, within the drift the path flown along its two odometry legs can explain
(``loop.consistency_drift_fraction`` of their length plus ``loop.max_drift_floor_m``: the two legs are flown along the
same places, so their drifts mostly cancel, and the fraction is tighter than the drift gate's). The loops kept are a
largest set of mutually consistent ones (greedy maximum clique: by number of consistent peers, then inliers, each added
only if consistent with all kept so far). A false loop (a place that looks like another) contradicts the true loops of
the same revisit."""

from __future__ import annotations

import numpy as np

from onboard.config import LoopConfig
from onboard.geometry.se3 import inverse

from .verification import Loop


def cycle_error_m(a: Loop, b: Loop, poses: np.ndarray) -> float:
    """Translation of the cycle a.query -> a.match -> b.match -> b.query -> a.query (loops' T_match_query, odometry
    legs from the onboard poses (M, 4, 4))."""
    leg_matches = inverse(poses[a.match]) @ poses[b.match]
    leg_queries = inverse(poses[b.query]) @ poses[a.query]
    cycle = inverse(a.T_match_query) @ leg_matches @ b.T_match_query @ leg_queries
    return float(np.linalg.norm(cycle[:3, 3]))


def consistent_set(loops: list[Loop], poses: np.ndarray, path_m: np.ndarray, cfg: LoopConfig) -> list[int]:
    """Indices into ``loops`` of a largest mutually consistent subset (see the module docstring); path_m (M,) the
    distance flown to each node."""
    n = len(loops)
    if n < 2:
        return list(range(n))
    ok = np.eye(n, dtype=bool)
    for i in range(n):
        for j in range(i + 1, n):
            a, b = loops[i], loops[j]
            legs = abs(path_m[a.match] - path_m[b.match]) + abs(path_m[a.query] - path_m[b.query])
            allowed = cfg.consistency_drift_fraction * legs + cfg.max_drift_floor_m
            ok[i, j] = ok[j, i] = cycle_error_m(a, b, poses) <= allowed
    kept: list[int] = []
    order = sorted(range(n), key=lambda i: (-int(ok[i].sum()), -loops[i].inliers, i))  # ties: the most inliers
    for i in order:
        if all(ok[i, k] for k in kept):
            kept.append(int(i))
    return sorted(kept)
