"""The GTSAM pose graph: a drifting square loop closed by one loop edge, and a false loop that must not bend it."""
import numpy as np
import pytest

from onboard.config import PoseGraphConfig
from onboard.geometry.se3 import inverse, make_pose, so3_exp
from offboard.pose_graph.graph import Edge, odometry_edges, odometry_sigmas, optimize

SIDE, PER_SIDE = 20.0, 10


def square_loop():
    """True poses around a 20 m square (camera z forward, turning left at each corner), ending at the start."""
    poses, T = [], np.eye(4)
    step = make_pose(np.eye(3), [0, 0, SIDE / PER_SIDE])
    turn = make_pose(so3_exp([0, -np.pi / 2, 0]), [0, 0, 0])
    for side in range(4):
        for k in range(PER_SIDE):
            poses.append(T.copy())
            T = T @ step
        T = T @ turn
    poses.append(T.copy())  # back at the start
    return np.array(poses)


def drifted(true_poses, yaw_deg_per_step=0.2, scale=1.0):
    """The odometry's chain: every relative pose with a yaw bias (8 degrees around the square) and a scale error."""
    out = [true_poses[0]]
    bias = make_pose(so3_exp([0, np.radians(yaw_deg_per_step), 0]), [0, 0, 0])
    for a, b in zip(true_poses[:-1], true_poses[1:]):
        rel = inverse(a) @ b
        rel[:3, 3] *= scale
        out.append(out[-1] @ rel @ bias)
    return np.array(out)


def _position_errors(a, b):
    return np.linalg.norm(a[:, :3, 3] - b[:, :3, 3], axis=1)


def _graph(initial, cfg, extra=()):
    edges = odometry_edges(initial, np.full(len(initial), 0.9), cfg)
    loop_sigmas = np.array([np.radians(0.05)] * 3 + [0.01] * 3)
    edges.append(Edge(0, len(initial) - 1, np.eye(4), loop_sigmas, loop=True))  # the end is the start
    edges += [Edge(i, j, T, loop_sigmas, loop=True) for i, j, T in extra]
    return optimize(initial, edges, cfg)


def test_a_loop_edge_takes_the_drift_out_of_a_square():
    truth = square_loop()
    initial = drifted(truth)
    cfg = PoseGraphConfig()
    before = _position_errors(initial, truth)
    result = _graph(initial, cfg)
    after = _position_errors(result.poses, truth)
    assert before.max() > 2.0  # the drift is real: far beyond what the odometry's sigmas allow
    assert after.max() < 0.05
    assert result.error_after < result.error_before
    assert result.loop_weights[0] > 0.5
    np.testing.assert_allclose(result.poses[0], initial[0], atol=1e-6)  # node 0 holds the frame


def test_a_false_loop_is_down_weighted_and_does_not_bend_the_map():
    truth = square_loop()
    initial = drifted(truth)
    cfg = PoseGraphConfig()  # the graduated Cauchy kernel
    good = _graph(initial, cfg)
    # a wrong place match: node 25 said to be 1 m in front of node 5 (they are ~14 m apart)
    bad = _graph(initial, cfg, extra=[(5, 25, make_pose(np.eye(3), [0, 0, 1.0]))])
    assert bad.loop_weights[1] < 0.01 and bad.loop_weights[0] > 0.5
    shift = _position_errors(bad.poses, good.poses)
    assert shift.max() < 0.02
    plain = _graph(initial, PoseGraphConfig(robust_kernel="none"), extra=[(5, 25, make_pose(np.eye(3), [0, 0, 1.0]))])
    assert _position_errors(plain.poses, good.poses).max() > 3 * shift.max()  # without a kernel it would


def test_odometry_sigmas_grow_with_distance_and_poor_quality():
    cfg = PoseGraphConfig()
    short, long = make_pose(np.eye(3), [0, 0, 0.1]), make_pose(np.eye(3), [0, 0, 5.0])
    assert odometry_sigmas(long, 1.0, cfg)[3] > odometry_sigmas(short, 1.0, cfg)[3]
    assert odometry_sigmas(long, 0.5, cfg)[3] == pytest.approx(2 * odometry_sigmas(long, 1.0, cfg)[3])
    assert odometry_sigmas(long, 0.0, cfg)[3] == cfg.broken_edge_sigma_m  # a restarted chain


def test_a_segment_break_leaves_no_odometry_edge():
    poses = square_loop()[:6]
    edges = odometry_edges(poses, np.ones(6), PoseGraphConfig(), breaks=frozenset({3}))
    assert [(e.i, e.j) for e in edges] == [(0, 1), (1, 2), (3, 4), (4, 5)]


def test_odometry_edges_measured_apart_from_the_poses_are_what_the_graph_keeps():
    # the kept poses are 3 % short (as poses tracked on a biased map can be); the odometry measured the true motion
    truth = square_loop()
    kept = drifted(truth, yaw_deg_per_step=0.0, scale=0.97)
    measured = np.array([np.eye(4)] + [inverse(a) @ b for a, b in zip(truth[:-1], truth[1:])])
    edges = odometry_edges(kept, np.ones(len(kept)), PoseGraphConfig(), measured=measured)
    np.testing.assert_allclose(edges[5].T_i_j, measured[6])
    result = optimize(kept, edges, PoseGraphConfig())
    assert _position_errors(result.poses, truth).max() < 1e-3  # the chain of measured edges, not the kept poses
    from_poses = odometry_edges(kept, np.ones(len(kept)), PoseGraphConfig())
    assert np.linalg.norm(from_poses[5].T_i_j[:3, 3]) == pytest.approx(0.97 * SIDE / PER_SIDE)
