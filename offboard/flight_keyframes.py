"""The keyframes of a whole flight as one ordered sequence (the pose graph's nodes), from its submaps.

Neighbouring submaps share their boundary keyframe: the last keyframe of submap s and the first of s + 1 are one
node (same id and stamp), member of both. A resumed flight (a new segment in ``flight.json``) restarts the odometry
from a new origin: the first node of each segment has no edge to the node before.

Frames: every ``T_world_cam`` is the onboard world frame (the pose each keyframe kept: tracked on its submap's map, or
the odometry's), OpenCV camera axes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from onboard.frontend.features import Features
from onboard.geometry.camera import PinholeIntrinsics
from onboard.submap.format import Submap, decode_image


@dataclass
class FlightNode:
    """One keyframe of the flight. submaps: the ids of the submaps holding it (two at a boundary); rows: its position
    in each of those submaps' keyframe databases; segment: the flight segment it belongs to; edge_quality: the
    odometry's quality of the chain from the previous node (0: restarted, no edge); edge_T (4, 4): the odometry's own
    pose of this node in the previous node's camera (identity where there is no edge)."""

    keyframe_id: int
    stamp_ns: int
    T_world_cam: np.ndarray
    edge_quality: float
    segment: int
    submaps: list[int] = field(default_factory=list)
    rows: list[int] = field(default_factory=list)
    edge_T: np.ndarray = field(default_factory=lambda: np.eye(4))


class FlightKeyframes:
    """The nodes of a flight's submaps (in submap order) and what each keyframe holds: keypoints with their 3D points
    (its database), its stored image, its submap's Gaussians."""

    def __init__(self, submaps: list[Submap], intrinsics: PinholeIntrinsics, segment_starts: tuple[int, ...] = (0,)):
        """segment_starts: the first submap id of each flight segment (``flight.json``'s segments)."""
        self.submaps = {m.submap_id: m for m in submaps}
        self.intrinsics = intrinsics
        self.nodes: list[FlightNode] = []
        starts = sorted(set(segment_starts))
        for m in sorted(submaps, key=lambda m: m.submap_id):
            segment = max([i for i, s in enumerate(starts) if s <= m.submap_id], default=0)
            db = m.keyframes
            for row in range(len(db)):
                last = self.nodes[-1] if self.nodes else None
                if row == 0 and last is not None and last.keyframe_id == int(db.ids[0]) and \
                        last.stamp_ns == int(db.stamps_ns[0]) and last.segment == segment:
                    last.submaps.append(m.submap_id)  # the shared boundary keyframe
                    last.rows.append(0)
                    continue
                restarted = last is None or last.segment != segment
                self.nodes.append(FlightNode(int(db.ids[row]), int(db.stamps_ns[row]),
                                             db.T_world_cam[row].copy(), 0.0 if restarted else float(db.edge_quality[row]),
                                             segment, [m.submap_id], [row],
                                             np.eye(4) if restarted else db.edge_T[row].copy()))

    def __len__(self) -> int:
        return len(self.nodes)

    @property
    def poses(self) -> np.ndarray:
        """(M, 4, 4) every node's T_world_cam."""
        return np.array([n.T_world_cam for n in self.nodes]).reshape(-1, 4, 4)

    @property
    def odometry_edges_T(self) -> np.ndarray:
        """(M, 4, 4) every node's ``edge_T``: the odometry's relative motion into it from the node before."""
        return np.array([n.edge_T for n in self.nodes]).reshape(-1, 4, 4)

    @property
    def stamps_ns(self) -> np.ndarray:
        return np.array([n.stamp_ns for n in self.nodes], np.int64)

    def path_length_m(self) -> np.ndarray:
        """(M,) the distance flown from the first node to each, along the nodes."""
        p = self.poses[:, :3, 3]
        steps = np.linalg.norm(np.diff(p, axis=0), axis=1) if len(p) > 1 else np.zeros(0)
        return np.concatenate([[0.0], np.cumsum(steps)])

    def _home(self, i: int) -> tuple[Submap, int]:
        """The submap the node was made in (its first) and its row there."""
        node = self.nodes[i]
        return self.submaps[node.submaps[0]], node.rows[0]

    def keypoints(self, i: int) -> tuple[Features, np.ndarray]:
        """Node ``i``'s keypoints as :class:`Features` (all have stereo depth; scores are not stored: 1) and their
        points (N, 3) in its camera frame."""
        m, row = self._home(i)
        db = m.keyframes
        rows = db.keypoints_of(row)
        kp = db.keypoints[rows].astype(np.float32)
        features = Features(kp, np.ones(len(kp), np.float32), db.descriptors[rows].astype(np.float32),
                            (self.intrinsics.width, self.intrinsics.height))
        return features, db.points_cam[rows].astype(np.float64)

    def descriptors(self, i: int) -> np.ndarray:
        """(N, D) float32 the node's ALIKED descriptors."""
        m, row = self._home(i)
        return m.keyframes.descriptors[m.keyframes.keypoints_of(row)].astype(np.float32)

    def image(self, i: int) -> Optional[np.ndarray]:
        """The node's stored left image (RGB or gray uint8), None when the drone kept none."""
        for submap_id in self.nodes[i].submaps:
            data = self.submaps[submap_id].images.get(self.nodes[i].keyframe_id)
            if data:
                return decode_image(data)
        return None

    def map_submap(self, i: int) -> Submap:
        """The submap whose map holds node ``i``'s view (the last one it belongs to: at a boundary, the next submap
        was seeded from it)."""
        return self.submaps[self.nodes[i].submaps[-1]]
