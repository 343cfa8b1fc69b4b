"""A mapping keyframe as the renderer sees it: image and stereo depth resized to the render scale, its pose."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from ..frontend.keyframe_record import KeyframeRecord
from ..geometry.camera import PinholeIntrinsics
from ..geometry.se3 import transform_points


@dataclass
class MappingView:
    """keyframe_id: the record's frame index; camera: the render-scale intrinsics; image (h, w, 3) float32 in [0, 1];
    depth (h, w) float32 m (0 = invalid: no stereo depth, NaN or farther than the limit); T_world_cam (4, 4) float64,
    the pose mapping uses (set by tracking); points_cam (P, 3): a sparse sample of the depth's points, camera frame
    (what the keyframe window counts overlap with)."""

    keyframe_id: int
    camera: PinholeIntrinsics
    image: torch.Tensor
    depth: torch.Tensor
    T_world_cam: np.ndarray
    points_cam: np.ndarray

    @classmethod
    def from_record(cls, record: KeyframeRecord, intrinsics: PinholeIntrinsics, scale: float,
                    max_depth_m: float, sample_stride_px: int = 16) -> "MappingView":
        """The record's image (INTER_AREA) and depth (nearest: no mixing across depth edges or with invalid pixels)
        at ``scale`` of ``intrinsics``' size."""
        camera = intrinsics.scaled(scale)
        size = (camera.width, camera.height)
        image = record.image if record.image.ndim == 3 else np.repeat(record.image[:, :, None], 3, axis=2)
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
        depth = cv2.resize(record.depth, size, interpolation=cv2.INTER_NEAREST).astype(np.float32)
        depth[~np.isfinite(depth) | (depth < 0) | (depth > max_depth_m)] = 0.0
        v, u = np.mgrid[sample_stride_px // 2:camera.height:sample_stride_px, sample_stride_px // 2:camera.width:sample_stride_px]
        d = depth[v, u]
        ok = d > 0
        points = camera.unproject(np.stack([u[ok], v[ok]], axis=1), d[ok])
        return cls(record.index, camera, torch.from_numpy(image), torch.from_numpy(depth),
                   np.asarray(record.T_world_cam, np.float64), points)

    @property
    def valid_depth(self) -> torch.Tensor:
        """(h, w) bool: pixels with stereo depth."""
        return self.depth > 0

    def points_world(self) -> np.ndarray:
        """(P, 3) the depth sample in the world frame, at the current pose."""
        return transform_points(self.T_world_cam, self.points_cam)
