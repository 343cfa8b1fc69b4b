"""The keyframe database of a submap: what loop detection reads, no images.

Per mapping keyframe k of K: its id (the frame index), stamp, the pose kept (``T_world_cam``, tracked on the map or
the odometry's prior), the odometry's pose, the odometry's relative-pose edge from the previous mapping keyframe
with its quality, its ALIKED keypoints with descriptors and stereo-depth points, and a global descriptor slot (G = 0
onboard; filled by place recognition offboard). The keypoints of all keyframes are stacked: keyframe k owns rows
``offsets[k]:offsets[k + 1]``.

Saved as ``keyframes.npz``, plain arrays read back with ``allow_pickle=False`` and checked: shapes agree, values are
finite, offsets are monotonic.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from ..errors import InputError
from ..frontend.keyframe_record import KeyframeRecord
from ..io.npz import npz_bytes, read_npz


class KeyframeDatabaseError(InputError):
    """Bytes that are not a readable keyframe database (the message says what is wrong)."""


@dataclass(frozen=True)
class KeyframeEntry:
    """One mapping keyframe as the database keeps it. T_world_cam / T_odometry (4, 4) float64; edge_T (4, 4): the
    odometry's pose of this keyframe in the previous one's camera (identity with quality 0: no edge, the first
    keyframe or a restarted pose chain); keypoints (N, 2) float32 px, descriptors (N, D) float16, points_cam (N, 3)
    float32 m in the keyframe's camera frame."""

    keyframe_id: int
    stamp_ns: int
    T_world_cam: np.ndarray
    T_odometry: np.ndarray
    edge_T: np.ndarray
    edge_quality: float
    tracked: bool
    keypoints: np.ndarray
    descriptors: np.ndarray
    points_cam: np.ndarray

    @classmethod
    def from_record(cls, record: KeyframeRecord, T_world_cam: np.ndarray, tracked: bool, edge_T: np.ndarray,
                    edge_quality: float) -> "KeyframeEntry":
        f = record.features
        return cls(record.index, record.stamp_ns, np.asarray(T_world_cam, np.float64).copy(),
                   np.asarray(record.T_world_cam, np.float64).copy(), np.asarray(edge_T, np.float64).copy(),
                   float(edge_quality), bool(tracked), f.keypoints.astype(np.float32),
                   f.descriptors.astype(np.float16), record.points_cam.astype(np.float32))


@dataclass(frozen=True)
class KeyframeDatabase:
    """The arrays of K keyframes with N keypoints in all (see the module docstring)."""

    ids: np.ndarray  # (K,) int64
    stamps_ns: np.ndarray  # (K,) int64
    T_world_cam: np.ndarray  # (K, 4, 4) float64
    T_odometry: np.ndarray  # (K, 4, 4) float64
    edge_T: np.ndarray  # (K, 4, 4) float64
    edge_quality: np.ndarray  # (K,) float32
    tracked: np.ndarray  # (K,) bool
    offsets: np.ndarray  # (K + 1,) int64
    keypoints: np.ndarray  # (N, 2) float32
    descriptors: np.ndarray  # (N, D) float16
    points_cam: np.ndarray  # (N, 3) float32
    global_descriptors: np.ndarray  # (K, G) float32

    def __len__(self) -> int:
        return len(self.ids)

    @classmethod
    def from_entries(cls, entries: list[KeyframeEntry], descriptor_dim: int = 128) -> "KeyframeDatabase":
        counts = [len(e.keypoints) for e in entries]
        dim = entries[0].descriptors.shape[1] if entries else descriptor_dim

        def stack(name, shape, dtype):
            rows = [getattr(e, name) for e in entries]
            return np.concatenate(rows).astype(dtype) if rows else np.zeros(shape, dtype)

        return cls(np.array([e.keyframe_id for e in entries], np.int64),
                   np.array([e.stamp_ns for e in entries], np.int64),
                   np.array([e.T_world_cam for e in entries], np.float64).reshape(-1, 4, 4),
                   np.array([e.T_odometry for e in entries], np.float64).reshape(-1, 4, 4),
                   np.array([e.edge_T for e in entries], np.float64).reshape(-1, 4, 4),
                   np.array([e.edge_quality for e in entries], np.float32),
                   np.array([e.tracked for e in entries], bool),
                   np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
                   stack("keypoints", (0, 2), np.float32), stack("descriptors", (0, dim), np.float16),
                   stack("points_cam", (0, 3), np.float32), np.zeros((len(entries), 0), np.float32))

    def keypoints_of(self, k: int) -> slice:
        """The rows of keyframe ``k`` (its position, not its id) in the stacked keypoint arrays."""
        return slice(int(self.offsets[k]), int(self.offsets[k + 1]))

    def to_bytes(self) -> bytes:
        """An uncompressed ``.npz`` of the arrays."""
        return npz_bytes({f.name: getattr(self, f.name) for f in fields(self)})

    @classmethod
    def from_bytes(cls, data: bytes) -> "KeyframeDatabase":
        """Parse and check :meth:`to_bytes`' archive; :class:`KeyframeDatabaseError` on anything malformed."""
        try:
            a = read_npz(data)
        except ValueError as e:
            raise KeyframeDatabaseError(f"not a keyframe database ({e})") from None
        names = [f.name for f in fields(cls)]
        missing = sorted(set(names) - set(a))
        if missing:
            raise KeyframeDatabaseError(f"lacks the arrays {missing}")
        expected = {"ids": np.int64, "stamps_ns": np.int64, "T_world_cam": np.float64, "T_odometry": np.float64,
                    "edge_T": np.float64, "edge_quality": np.float32, "tracked": np.bool_, "offsets": np.int64,
                    "keypoints": np.float32, "descriptors": np.float16, "points_cam": np.float32,
                    "global_descriptors": np.float32}
        for name, dtype in expected.items():
            if a[name].dtype != dtype:
                raise KeyframeDatabaseError(f"{name} is {a[name].dtype}, expected {np.dtype(dtype)}")
        k, n = len(a["ids"]), len(a["keypoints"])
        shapes = {"ids": (k,), "stamps_ns": (k,), "T_world_cam": (k, 4, 4), "T_odometry": (k, 4, 4),
                  "edge_T": (k, 4, 4), "edge_quality": (k,), "tracked": (k,), "offsets": (k + 1,),
                  "keypoints": (n, 2), "points_cam": (n, 3)}
        for name, shape in shapes.items():
            if a[name].shape != shape:
                raise KeyframeDatabaseError(f"{name} has shape {a[name].shape}, expected {shape}")
        if a["descriptors"].ndim != 2 or len(a["descriptors"]) != n:
            raise KeyframeDatabaseError(f"descriptors has shape {a['descriptors'].shape}, expected ({n}, D)")
        if a["global_descriptors"].ndim != 2 or len(a["global_descriptors"]) != k:
            raise KeyframeDatabaseError(f"global_descriptors has shape {a['global_descriptors'].shape}, "
                                        f"expected ({k}, G)")
        offsets = a["offsets"]
        if offsets[0] != 0 or offsets[-1] != n or (np.diff(offsets) < 0).any():
            raise KeyframeDatabaseError(f"offsets do not split the {n} keypoints in order")
        for name in ("T_world_cam", "T_odometry", "edge_T", "edge_quality", "keypoints", "descriptors",
                     "points_cam", "global_descriptors"):
            if not np.isfinite(a[name]).all():
                raise KeyframeDatabaseError(f"{name} holds NaN or infinity")
        if ((a["edge_quality"] < 0) | (a["edge_quality"] > 1)).any():
            raise KeyframeDatabaseError("edge_quality outside [0, 1]")
        return cls(**{name: a[name] for name in names})
