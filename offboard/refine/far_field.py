"""Far-field Gaussians for what the onboard seeding never reached: sky and whatever lay past its depth limit (30 m).

Refinement starts from the onboard map, which covers only what each keyframe's stereo depth seeded; left alone, it
stretches near Gaussians over the sky, at a depth that is wrong for every view but the ones they were fitted from (on
the urban benchmark flight the new sky pixels of held-out views scored 15.5 dB against 26 dB for new near ones). So,
before refinement, each keyframe in turn is rendered with the map and the far-field Gaussians added so far; on a grid
of ``refine.far_field_stride`` pixels, every cell the render leaves uncovered (silhouette < 0.5) gets one sphere on
its ray at ``refine.far_field_distance_m`` from the camera (far enough that the submap's own travel barely moves it),
its radius half a cell's footprint there, the cell's mean color, opacity 0.5 (the onboard seeding's), tagged with the
keyframe. Refinement then fits them with the rest; the scale regularisation leaves them out (it flattens surfaces;
the far field has none to flatten), see :func:`near_field`.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from onboard.config import RefineConfig
from onboard.geometry.se3 import transform_points
from onboard.splat.gaussians import GaussianMap
from onboard.splat.render import render

SEED_OPACITY = 0.5
UNCOVERED = 0.5


def far_field_gaussians(gaussians: GaussianMap, views: list, cfg: RefineConfig) -> GaussianMap:
    """The far-field spheres for ``views`` (:class:`offboard.refine.structure.TrainingView`, each image (h, w, 3)) of
    a submap mapped by ``gaussians``, as a map of the same layout (isotropic or not); may be empty."""
    stride, distance = cfg.far_field_stride, cfg.far_field_distance_m
    seeded = gaussians.select(torch.zeros(len(gaussians), dtype=torch.bool))
    both = gaussians.select(torch.ones(len(gaussians), dtype=torch.bool))  # the map and the far field so far
    for view in views:
        cam = view.camera
        with torch.no_grad():
            silhouette = render(both, cam, view.T_world_cam).silhouette.numpy()
        v, u = np.mgrid[stride // 2:cam.height:stride, stride // 2:cam.width:stride]
        open_cells = silhouette[v, u] < UNCOVERED
        if not open_cells.any():
            continue
        u, v = u[open_cells].astype(np.float64), v[open_cells].astype(np.float64)
        rays = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], axis=1)
        points = rays / np.linalg.norm(rays, axis=1, keepdims=True) * distance
        cell_color = cv2.blur(view.image.numpy(), (stride, stride))[v.astype(int), u.astype(int)]
        radius = 0.5 * stride * distance / cam.fx
        new = GaussianMap.create(transform_points(view.T_world_cam, points), np.full(len(points), radius),
                                 np.clip(cell_color, 0.0, 1.0), np.full(len(points), SEED_OPACITY),
                                 keyframe_ids=np.full(len(points), view.keyframe_id), isotropic=gaussians.isotropic,
                                 dtype=gaussians.means.dtype)
        seeded.add(new)
        both.add(new)
    return seeded


def near_field(gaussians: GaussianMap, camera_centres: torch.Tensor, cfg: RefineConfig) -> torch.Tensor:
    """(N,) bool: the Gaussians nearer to some keyframe camera (``camera_centres`` (K, 3), world) than half the
    far-field distance: the ones the scale regularisation acts on."""
    d = torch.cdist(gaussians.means.detach(), camera_centres.to(gaussians.means.dtype)).min(dim=1).values
    return d < 0.5 * cfg.far_field_distance_m
