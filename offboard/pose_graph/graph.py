"""A keyframe pose graph optimised with GTSAM: Pose3 variables, odometry edges between consecutive keyframes with
sigmas from their quality, loop edges under a robust cost so that a false loop cannot bend the map, Levenberg-
Marquardt.

The odometry edges (``pose_graph.odometry_edges``): ``odometry`` (default), the drone odometry's own motion between
the two keyframes (the keyframe database's ``edge_T``); ``kept``, the difference of the poses the keyframes kept
(tracked on the onboard map where they were). The onboard map's tracking is not independent of the poses before it
(the map was built from them) and, fitted with the few iterations a drone's CPU affords, can bias the motion: on the
indoor loop flight the kept poses come out 0.9 % short and the odometry's are not (ATE after closure 0.040 m with
``kept``, 0.013 m with ``odometry``).

The robust cost on the loop edges (``pose_graph.robust_kernel``): ``cauchy`` (default) or ``huber``, an M-estimator
graduated from a width where it is flat (least squares: there a true loop's residual is small however far the drift
carried the poses; from the onboard poses a long drift makes every true loop look like an outlier) down to
``kernel_width``, so that a loop the others contradict loses its weight; ``gnc``, GTSAM's graduated non-convexity with a truncated
least-squares cost (odometry edges known inliers), which needs odometry sigmas that cover the actual drift; ``none``.

Frames: poses are ``T_world_cam`` (4, 4); an edge ``T_i_j`` is the pose of node j in node i's camera frame. Sigmas
are in GTSAM's Pose3 tangent order: rotation (rad) x 3, then translation (m) x 3.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import gtsam
import numpy as np

from onboard.config import PoseGraphConfig
from onboard.geometry.se3 import inverse, rotation_angle_deg

GAUGE_SIGMA = 1e-6  # the first node's prior: fixes the frame of the solution
SEGMENT_SIGMA = 1e3  # a later segment's first node: free to move where loops put it
GRADUATION = (1000.0, 100.0, 30.0, 10.0, 3.0, 1.0)  # kernel widths (times kernel_width), widest first


@dataclass(frozen=True)
class Edge:
    """i -> j: T_i_j (4, 4), sigmas (6,) (rotation rad x 3, translation m x 3); loop: under the robust kernel."""

    i: int
    j: int
    T_i_j: np.ndarray
    sigmas: np.ndarray
    loop: bool = False


@dataclass
class GraphResult:
    """poses (M, 4, 4) optimised; error_before / error_after: the graph's least-squares error at the onboard poses and
    at the solution (loops at their final weight);
    iterations: of Levenberg-Marquardt (-1 under GNC);
    loop_weights (L,): each loop edge's final robust weight in [0, 1] (1: fully trusted; under ~0.1: rejected by
    the kernel)."""

    poses: np.ndarray
    error_before: float
    error_after: float
    iterations: int
    loop_weights: np.ndarray


def odometry_sigmas(T_i_j: np.ndarray, quality: float, cfg: PoseGraphConfig) -> np.ndarray:
    """(6,) sigmas of an odometry edge: proportional to the distance moved (each with a floor), divided by the edge's
    quality; a restarted chain (quality 0) barely constrains."""
    if quality <= 0:
        return np.array([np.radians(cfg.broken_edge_sigma_deg)] * 3 + [cfg.broken_edge_sigma_m] * 3)
    q = max(quality, 0.05)
    dist = float(np.linalg.norm(T_i_j[:3, 3]))
    t = max(cfg.odometry_sigma_translation * dist, cfg.odometry_sigma_floor_m) / q
    r = np.radians(max(cfg.odometry_sigma_rotation_deg * dist, cfg.odometry_sigma_floor_deg)) / q
    return np.array([r] * 3 + [t] * 3)


def odometry_edges(poses: np.ndarray, qualities: np.ndarray, cfg: PoseGraphConfig,
                   breaks: frozenset[int] = frozenset(), measured: Optional[np.ndarray] = None) -> list[Edge]:
    """Edges between consecutive poses (M, 4, 4), with qualities (M,) (entry j: the chain from j - 1 to j); no edge
    into a node in ``breaks`` (a new flight segment: another origin). Each edge is ``measured[j]`` (M, 4, 4: node j in
    node j - 1's camera, e.g. the odometry's own motion) when given, else the difference of the two poses."""
    edges = []
    for j in range(1, len(poses)):
        if j in breaks:
            continue
        T = inverse(poses[j - 1]) @ poses[j] if measured is None else np.asarray(measured[j], np.float64)
        edges.append(Edge(j - 1, j, T, odometry_sigmas(T, float(qualities[j]), cfg)))
    return edges


def _pose3(T: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(np.asarray(T, np.float64))


def _noise(sigmas: np.ndarray, robust: bool, cfg: PoseGraphConfig):
    base = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, np.float64))
    if not robust or cfg.robust_kernel in ("none", "gnc"):
        return base
    kernel = {"cauchy": gtsam.noiseModel.mEstimator.Cauchy, "huber": gtsam.noiseModel.mEstimator.Huber}
    return gtsam.noiseModel.Robust.Create(kernel[cfg.robust_kernel].Create(cfg.kernel_width), base)


def optimize(poses: np.ndarray, edges: list[Edge], cfg: PoseGraphConfig,
             segment_starts: frozenset[int] = frozenset()) -> GraphResult:
    """Optimise the poses (M, 4, 4, the initial values) under ``edges``; node 0 is held where it is, the first node
    of a later segment (``segment_starts``) only loosely."""
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for i, T in enumerate(poses):
        values.insert(i, _pose3(T))
    graph.add(gtsam.PriorFactorPose3(0, _pose3(poses[0]), gtsam.noiseModel.Isotropic.Sigma(6, GAUGE_SIGMA)))
    for i in sorted(segment_starts - {0}):
        graph.add(gtsam.PriorFactorPose3(i, _pose3(poses[i]), gtsam.noiseModel.Isotropic.Sigma(6, SEGMENT_SIGMA)))
    loop_factors = []
    for e in edges:
        if e.loop:
            loop_factors.append((graph.size(), e))
        graph.add(gtsam.BetweenFactorPose3(e.i, e.j, _pose3(e.T_i_j), _noise(e.sigmas, False, cfg)))  # plain
    lm = gtsam.LevenbergMarquardtParams()
    lm.setMaxIterations(cfg.max_iterations)
    before = graph.error(values)
    if cfg.robust_kernel == "gnc" and loop_factors:
        params = gtsam.GncLMParams(lm)
        loops = {index for index, _ in loop_factors}
        params.setKnownInliers([i for i in range(graph.size()) if i not in loops])
        optimizer = gtsam.GncLMOptimizer(graph, values, params)
        optimizer.setInlierCostThresholdsAtProbability(cfg.gnc_inlier_probability)
        result = optimizer.optimize()
        factor_weights = np.asarray(optimizer.getWeights())
        weights = np.array([factor_weights[index] for index, _ in loop_factors])
        iterations = -1  # GNC runs one LM per step of its schedule
    else:
        # graduated: least squares first (a kernel this wide is flat), where a true loop's residual is small however
        # far the drift carried the poses; then narrower kernels, each from the previous solution, down to
        # kernel_width, so that a loop the others contradict loses its weight while the consistent ones keep theirs
        # (started narrow, from the onboard poses, a long drift makes every true loop look like an outlier)
        iterations = 0
        widths = [cfg.kernel_width * f for f in GRADUATION] if cfg.robust_kernel != "none" and loop_factors else [0]
        result = values
        for width in widths:
            stage = _with_loops(graph, loop_factors, cfg.model_copy(update={"kernel_width": width})) if width else graph
            optimizer = gtsam.LevenbergMarquardtOptimizer(stage, result, lm)
            result = optimizer.optimize()
            iterations += int(optimizer.iterations())
        weights = np.array([_robust_weight(e, result, cfg) for _, e in loop_factors])
    out = np.array([result.atPose3(i).matrix() for i in range(len(poses))]).reshape(-1, 4, 4)
    return GraphResult(out, float(before), float(_plain_error(graph, result, loop_factors, weights)), iterations,
                       weights)


def _with_loops(graph, loop_factors, cfg: PoseGraphConfig):
    """A copy of ``graph`` whose loop factors carry ``cfg``'s kernel."""
    out = gtsam.NonlinearFactorGraph()
    loops = dict(loop_factors)
    for i in range(graph.size()):
        if i in loops:
            e = loops[i]
            out.add(gtsam.BetweenFactorPose3(e.i, e.j, _pose3(e.T_i_j), _noise(e.sigmas, True, cfg)))
        else:
            out.add(graph.at(i))
    return out


def _plain_error(graph, values, loop_factors, weights) -> float:
    """The graph's error at ``values`` with each loop factor counted at its final weight."""
    total = graph.error(values)
    for (index, _), w in zip(loop_factors, weights):
        total -= (1.0 - float(w)) * graph.at(index).error(values)
    return total


def _robust_weight(edge: Edge, values, cfg: PoseGraphConfig) -> float:
    """The kernel's weight of a loop edge at the solution: w(r) of its whitened residual r (1 without a kernel)."""
    if cfg.robust_kernel in ("none", "gnc"):
        return 1.0
    T = inverse(values.atPose3(edge.i).matrix()) @ values.atPose3(edge.j).matrix()
    err = inverse(edge.T_i_j) @ T
    r = np.concatenate([np.radians([rotation_angle_deg(err[:3, :3])]) / edge.sigmas[0],
                        [np.linalg.norm(err[:3, 3]) / edge.sigmas[3]]])
    r = float(np.linalg.norm(r))
    k = cfg.kernel_width
    if cfg.robust_kernel == "cauchy":
        return 1.0 / (1.0 + (r / k) ** 2)
    return 1.0 if r <= k else k / r
