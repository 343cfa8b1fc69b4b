"""The keyframe as the front end hands it on: a public, saveable record (what mapping, the submap store and the
live hand-over to the mapping process take), apart from the odometry's private tracking state.

A record is plain arrays: its bytes (:meth:`KeyframeRecord.to_bytes`) are an ``.npz`` archive read back with
``allow_pickle=False`` and checked array by array, so a record from another process or a file is data.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..errors import InputError
from ..io.npz import npz_bytes, read_npz
from .features import DescriptorMap, Features


class KeyframeRecordError(InputError):
    """Bytes that are not a readable keyframe record (the message says what is wrong)."""


@dataclass(frozen=True)
class KeyframeRecord:
    """One keyframe of the odometry.

    index, stamp_ns: the frame's; reset_counter: the odometry's at this keyframe (a change: its pose chain restarted);
    T_world_cam (4, 4): the odometry's pose of the rectified left camera; image (H, W) or (H, W, 3) uint8: the left
    image; depth (H, W) float32 m, 0 = invalid: its stereo depth; features: the ALIKED keypoints (N, 2) that have
    stereo depth, with their descriptors (and the dense descriptor map when the odometry keeps it);
    points_cam (N, 3): those keypoints lifted with the depth, camera frame; edge_quality in [0, 1]: how good the
    odometry's chain of poses from the previous record handed on is (its lowest pose quality since; set by whoever
    picks the records, 1 by default).
    """

    index: int
    stamp_ns: int
    reset_counter: int
    T_world_cam: np.ndarray
    image: np.ndarray
    depth: np.ndarray
    features: Features
    points_cam: np.ndarray
    edge_quality: float = 1.0

    def to_bytes(self) -> bytes:
        """The record as an uncompressed ``.npz`` archive."""
        f = self.features
        arrays = {"meta": np.array([self.index, self.stamp_ns, self.reset_counter, *f.image_size], np.int64),
                  "T_world_cam": self.T_world_cam, "image": self.image, "depth": self.depth,
                  "keypoints": f.keypoints, "scores": f.scores, "descriptors": f.descriptors,
                  "points_cam": self.points_cam, "edge_quality": np.array([self.edge_quality], np.float64)}
        if f.descriptor_map is not None:
            m = f.descriptor_map
            arrays["map_geometry"] = np.array([*m.offset, *m.padded_size, m.scale], np.float64)
            arrays.update({f"map_c{i + 1}": c for i, c in enumerate(m.components)})
        return npz_bytes(arrays)

    @classmethod
    def from_bytes(cls, data: bytes) -> "KeyframeRecord":
        """Parse and check :meth:`to_bytes`' archive; :class:`KeyframeRecordError` on anything malformed."""
        try:
            a = read_npz(data)
        except ValueError as e:
            raise KeyframeRecordError(f"not a keyframe record: {e}") from None
        missing = {"meta", "T_world_cam", "image", "depth", "keypoints", "scores", "descriptors", "points_cam"} - set(a)
        if missing:
            raise KeyframeRecordError(f"keyframe record lacks {sorted(missing)}")
        meta = a["meta"]
        if meta.shape != (5,):
            raise KeyframeRecordError(f"keyframe record meta has shape {meta.shape}, expected (5,)")
        image, depth = a["image"], a["depth"]
        quality = a.get("edge_quality", np.ones(1))
        n = len(a["keypoints"])
        checks = [
            (a["T_world_cam"].shape == (4, 4) and np.isfinite(a["T_world_cam"]).all(), "T_world_cam is not a finite 4x4"),
            (quality.shape == (1,) and 0.0 <= float(quality[0]) <= 1.0, "edge_quality is not one number in [0, 1]"),
            (image.dtype == np.uint8 and image.ndim in (2, 3), "image is not (H, W[, 3]) uint8"),
            (depth.dtype == np.float32 and depth.shape == image.shape[:2], "depth is not float32 of the image's size"),
            (a["keypoints"].shape == (n, 2) and a["scores"].shape == (n,) and a["descriptors"].ndim == 2
             and len(a["descriptors"]) == n and a["points_cam"].shape == (n, 3), "keypoint arrays disagree in shape"),
        ]
        for ok, what in checks:
            if not ok:
                raise KeyframeRecordError(f"keyframe record: {what}")
        descriptor_map: Optional[DescriptorMap] = None
        if "map_geometry" in a:
            g = a["map_geometry"]
            comps = tuple(a.get(f"map_c{i}") for i in range(1, 5))
            if g.shape != (5,) or any(c is None or c.ndim != 4 for c in comps):
                raise KeyframeRecordError("keyframe record: malformed descriptor map")
            descriptor_map = DescriptorMap(comps, (int(g[0]), int(g[1])), (int(g[2]), int(g[3])), float(g[4]))
        features = Features(a["keypoints"].astype(np.float32), a["scores"].astype(np.float32),
                            a["descriptors"].astype(np.float32), (int(meta[3]), int(meta[4])), descriptor_map)
        return cls(int(meta[0]), int(meta[1]), int(meta[2]), a["T_world_cam"].astype(np.float64), image, depth,
                   features, a["points_cam"].astype(np.float64), float(quality[0]))
