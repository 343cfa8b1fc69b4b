"""offboard/flight_keyframes.py: a flight's submaps as one keyframe sequence (the boundary keyframe one node) with
the odometry's own edges."""
import numpy as np

from offboard.flight_keyframes import FlightKeyframes
from onboard.geometry.camera import PinholeIntrinsics
from onboard.geometry.se3 import make_pose
from onboard.splat.gaussians import GaussianMap
from onboard.submap.format import Submap
from onboard.submap.keyframes import KeyframeDatabase, KeyframeEntry

CAMERA = PinholeIntrinsics(100.0, 100.0, 31.5, 23.5, 64, 48)


def _entry(i: int, kept_z: float, edge_z: float, quality: float) -> KeyframeEntry:
    kept, edge = make_pose(np.eye(3), [0, 0, kept_z]), make_pose(np.eye(3), [0, 0, edge_z])
    return KeyframeEntry(i, i * 10**9, kept, kept, edge, quality, True, np.zeros((1, 2), np.float32),
                         np.zeros((1, 128), np.float16), np.ones((1, 3), np.float32))


def _submap(submap_id: int, entries: list[KeyframeEntry]) -> Submap:
    empty = GaussianMap.create(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)), np.zeros(0))
    return Submap(submap_id, empty, KeyframeDatabase.from_entries(entries), {})


def test_nodes_share_the_boundary_keyframe_and_carry_the_odometrys_edges():
    # kept poses 0.97 m apart; the odometry measured 1.0 m; keyframe 2 ends submap 0 and starts submap 1
    first = _submap(0, [_entry(0, 0.0, 0.0, 0.0), _entry(1, 0.97, 1.0, 0.9), _entry(2, 1.94, 1.0, 0.8)])
    second = _submap(1, [_entry(2, 1.94, 1.0, 0.8), _entry(3, 2.91, 1.0, 0.7)])
    kf = FlightKeyframes([first, second], CAMERA)
    assert [n.keyframe_id for n in kf.nodes] == [0, 1, 2, 3]
    assert kf.nodes[2].submaps == [0, 1]
    edges = kf.odometry_edges_T
    np.testing.assert_allclose(edges[1:, 2, 3], [1.0, 1.0, 1.0])
    np.testing.assert_allclose(np.diff(kf.poses[:, 2, 3]), [0.97, 0.97, 0.97])
    # a new flight segment from submap 1 on: no edge into its first node
    resumed = FlightKeyframes([first, _submap(1, [_entry(5, 0.0, 3.0, 0.0), _entry(6, 1.0, 1.0, 0.9)])], CAMERA,
                              segment_starts=(0, 1))
    np.testing.assert_allclose(resumed.odometry_edges_T[3], np.eye(4))
    assert resumed.nodes[3].edge_quality == 0.0
