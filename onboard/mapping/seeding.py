"""New Gaussians from a keyframe's stereo depth, where the map is empty or wrong (the released code's rule).

At every ``seed_stride_px``-th render pixel with a valid stereo depth (under ``seed_max_depth_m``) where the
current map's rendered silhouette is under ``seed_silhouette`` or its expected depth lies behind the stereo depth
by more than ``seed_depth_error`` (relative): an isotropic Gaussian at the back-projected pixel, radius
``seed_radius_px * depth / focal`` (the default 2: one seeding cell's footprint at the default stride; the released
code's one pixel leaves the silhouette under the tracking mask's 0.99 over most of the view), opacity
``seed_opacity``, the pixel's color, tagged with the keyframe id.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch

from ..config import MappingConfig
from ..geometry.se3 import transform_points
from ..splat.gaussians import GaussianMap
from ..splat.render import RenderOutput
from .view import MappingView


def seed_mask(view: MappingView, rendered: Optional[RenderOutput], cfg: MappingConfig) -> torch.Tensor:
    """(h, w) bool: the pixels of ``view`` that get a Gaussian (``rendered``: the current map seen from the view's
    pose; None = an empty map)."""
    h, w = view.depth.shape
    grid = torch.zeros(h, w, dtype=torch.bool)
    s = cfg.seed_stride_px
    grid[s // 2::s, s // 2::s] = True
    depth = view.depth
    want = grid & (depth > 0) & (depth <= cfg.seed_max_depth_m)
    if rendered is None:
        return want
    silhouette = rendered.silhouette.detach()
    expected = rendered.depth.detach() / silhouette.clamp_min(1e-6)
    behind = (expected - depth) > cfg.seed_depth_error * depth
    return want & ((silhouette < cfg.seed_silhouette) | behind)


def seed_gaussians(view: MappingView, rendered: Optional[RenderOutput], cfg: MappingConfig) -> GaussianMap:
    """The isotropic Gaussians seeded from ``view`` (world frame, at its pose); possibly none."""
    mask = seed_mask(view, rendered, cfg).numpy()
    v, u = np.nonzero(mask)
    d = view.depth.numpy()[v, u].astype(np.float64)
    cam = view.camera
    points = transform_points(view.T_world_cam, cam.unproject(np.stack([u, v], axis=1).astype(np.float64), d))
    radii = cfg.seed_radius_px * d / (0.5 * (cam.fx + cam.fy))
    colors = view.image.numpy()[v, u].astype(np.float64)
    return GaussianMap.create(points, radii, np.clip(colors, 0.0, 1.0), np.full(len(d), cfg.seed_opacity),
                              keyframe_ids=np.full(len(d), view.keyframe_id), isotropic=True)
