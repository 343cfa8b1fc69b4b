"""New Gaussians from a keyframe's stereo depth, where the map is empty or wrong (the released code's rule).

At every ``seed_stride_px``-th render pixel with a valid stereo depth (under ``seed_max_depth_m``) where the
current map's rendered silhouette is under ``seed_silhouette`` or its expected depth lies behind the stereo depth
by more than ``seed_depth_error`` (relative): an isotropic Gaussian at the back-projected pixel, radius
``seed_radius_px * depth / focal`` (the default 2: one seeding cell's footprint at the default stride; the released
code's one pixel leaves the silhouette under the tracking mask's 0.99 over most of the view), opacity
``seed_opacity``, the pixel's color, tagged with the keyframe id.

And where the map is too coarse for the view (``seed_coarse_ratio``): a surface first mapped from afar holds
Gaussians of a far seed's size; seen closer they blur it, and with no densification onboard nothing else would add
detail (urban, map at the true poses, first 300 frames: held-out 18.7 dB). Where the Gaussians covering a pixel are
over that many times the size a seed at their depth would have (:func:`footprint_ratio`), the pixel is seeded too, and
the coarse Gaussians whose centres lie on the surface seen there are removed (:func:`coarse_gaussians`): 21.1 dB.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch

from ..config import MappingConfig
from ..geometry.se3 import transform_points
from ..splat.gaussians import GaussianMap
from ..splat.render import RenderOutput, render_values
from .view import MappingView


def size_ratio(gaussians: GaussianMap, view: MappingView, cfg: MappingConfig) -> tuple[np.ndarray, np.ndarray]:
    """Each Gaussian's radius over the radius a seed at its depth in ``view`` would have (``seed_radius_px`` * depth /
    focal), (N,); and its centre in the view's camera frame, (N, 3). Behind the camera the ratio is 0."""
    T_cam_world = np.linalg.inv(view.T_world_cam)
    p = transform_points(T_cam_world, gaussians.means.detach().double().numpy())
    focal = 0.5 * (view.camera.fx + view.camera.fy)
    radius = gaussians.scales.detach().double().numpy().max(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(p[:, 2] > 1e-3, radius * focal / (cfg.seed_radius_px * p[:, 2]), 0.0)
    return ratio, p


def footprint_ratio(gaussians: GaussianMap, view: MappingView, cfg: MappingConfig,
                    backend: str = "auto") -> torch.Tensor:
    """(h, w): the alpha-weighted mean of :func:`size_ratio` over the Gaussians that cover each pixel of ``view``
    (one render, each Gaussian's color its ratio); 0 where nothing renders."""
    ratio, _ = size_ratio(gaussians, view, cfg)
    out = render_values(gaussians, torch.from_numpy(np.clip(ratio, 0.0, 1e3)), view.camera, view.T_world_cam, backend)
    return torch.where(out.silhouette > 1e-6, out.color[..., 0] / out.silhouette.clamp_min(1e-6),
                       torch.zeros_like(out.silhouette))


def _coarse_pixels(view: MappingView, rendered: RenderOutput, ratio: torch.Tensor, cfg: MappingConfig) -> torch.Tensor:
    """(h, w) bool: pixels with stereo depth, covered by the map, whose Gaussians are too coarse (see the module)."""
    depth = view.depth
    return (depth > 0) & (depth <= cfg.seed_max_depth_m) & (rendered.silhouette.detach() >= cfg.seed_silhouette) & \
        (ratio > cfg.seed_coarse_ratio)


def seed_mask(view: MappingView, rendered: Optional[RenderOutput], cfg: MappingConfig,
              ratio: Optional[torch.Tensor] = None) -> torch.Tensor:
    """(h, w) bool: the pixels of ``view`` that get a Gaussian (``rendered``: the current map seen from the view's
    pose; None = an empty map; ``ratio``: its :func:`footprint_ratio` there, None: not asked)."""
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
    mask = want & ((silhouette < cfg.seed_silhouette) | behind)
    if ratio is not None and cfg.seed_coarse_ratio > 0:
        mask |= want & _coarse_pixels(view, rendered, ratio, cfg)
    return mask


def coarse_gaussians(gaussians: GaussianMap, view: MappingView, rendered: RenderOutput, ratio: torch.Tensor,
                     cfg: MappingConfig) -> torch.Tensor:
    """(N,) bool: the Gaussians the coarse pixels' new seeds replace: over ``seed_coarse_ratio`` times a seed's size
    themselves, their centre seen at a coarse pixel and within ``seed_depth_error`` (relative) of its stereo depth (on
    the surface seen there, not behind it or in front)."""
    if cfg.seed_coarse_ratio <= 0 or not len(gaussians):
        return torch.zeros(len(gaussians), dtype=torch.bool)
    own, p = size_ratio(gaussians, view, cfg)
    coarse = _coarse_pixels(view, rendered, ratio, cfg).numpy()
    depth = view.depth.numpy()
    h, w = depth.shape
    candidate = np.nonzero(own > cfg.seed_coarse_ratio)[0]
    uv = np.rint(view.camera.project(p[candidate])).astype(np.int64)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    candidate, uv = candidate[inside], uv[inside]
    d = depth[uv[:, 1], uv[:, 0]]
    on_surface = coarse[uv[:, 1], uv[:, 0]] & (np.abs(p[candidate, 2] - d) < cfg.seed_depth_error * d)
    out = np.zeros(len(gaussians), bool)
    out[candidate[on_surface]] = True
    return torch.from_numpy(out)


def seed_gaussians(view: MappingView, rendered: Optional[RenderOutput], cfg: MappingConfig,
                   ratio: Optional[torch.Tensor] = None) -> GaussianMap:
    """The isotropic Gaussians seeded from ``view`` (world frame, at its pose) where :func:`seed_mask` says; possibly
    none."""
    mask = seed_mask(view, rendered, cfg, ratio).numpy()
    v, u = np.nonzero(mask)
    d = view.depth.numpy()[v, u].astype(np.float64)
    cam = view.camera
    points = transform_points(view.T_world_cam, cam.unproject(np.stack([u, v], axis=1).astype(np.float64), d))
    radii = cfg.seed_radius_px * d / (0.5 * (cam.fx + cam.fy))
    colors = view.image.numpy()[v, u].astype(np.float64)
    return GaussianMap.create(points, radii, np.clip(colors, 0.0, 1.0), np.full(len(d), cfg.seed_opacity),
                              keyframe_ids=np.full(len(d), view.keyframe_id), isotropic=True)
