"""Near-field Gaussians for the keyframes the onboard mapping had no time for, from their keypoints' stereo depth.

Live, the mapping process maps only the mapping keyframes it keeps up with; the others are catalogued into the
keyframe database (pose, image, ALIKED keypoints lifted with stereo depth) but seed nothing (on the urban benchmark
flight 10-17 of a submap's 27-39 keyframes seeded Gaussians). Refinement fits every keyframe image, and what only the
unmapped ones saw was left to the far-field spheres, 10 km out, though it lay a few meters away. So, before the far
field, each keyframe in turn is rendered with the map and the seeds so far; every keypoint with stereo depth up to
``refine.keypoint_seed_max_depth_m`` that lands where the render is uncovered (silhouette < 0.5) gets a sphere at its
3D point, radius ``refine.keypoint_seed_radius_px`` pixels' footprint at its depth, the image's (blurred) color
there, opacity 0.5 (the onboard seeding's), tagged with the keyframe. Mapped keyframes are covered already and gain
little; the rule does not ask which was which.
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
COLOR_BLUR_PX = 3


def keypoint_gaussians(gaussians: GaussianMap, views: list, cfg: RefineConfig) -> GaussianMap:
    """The spheres seeded from the keypoints of ``views`` (:class:`offboard.refine.structure.TrainingView`, each
    with ``points_cam`` (N, 3) m in its camera frame) where ``gaussians`` leave them uncovered, as a map of the same
    layout; may be empty."""
    seeded = gaussians.select(torch.zeros(len(gaussians), dtype=torch.bool))
    both = gaussians.select(torch.ones(len(gaussians), dtype=torch.bool))  # the map and the seeds so far
    for view in views:
        cam = view.camera
        p = np.asarray(view.points_cam, np.float64).reshape(-1, 3)
        p = p[np.isfinite(p).all(axis=1) & (p[:, 2] > 0.1) & (p[:, 2] <= cfg.keypoint_seed_max_depth_m)]
        if not len(p):
            continue
        uv = cam.project(p)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < cam.width - 0.5) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height - 0.5)
        p, uv = p[inside], uv[inside]
        u, v = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
        if len(both):
            with torch.no_grad():
                silhouette = render(both, cam, view.T_world_cam).silhouette.numpy()
            open_points = silhouette[v, u] < UNCOVERED
            p, u, v = p[open_points], u[open_points], v[open_points]
        if not len(p):
            continue
        color = cv2.blur(view.image.numpy(), (COLOR_BLUR_PX, COLOR_BLUR_PX))[v, u]
        radius = cfg.keypoint_seed_radius_px * p[:, 2] / (0.5 * (cam.fx + cam.fy))
        new = GaussianMap.create(transform_points(view.T_world_cam, p), radius, np.clip(color, 0.0, 1.0),
                                 np.full(len(p), SEED_OPACITY), keyframe_ids=np.full(len(p), view.keyframe_id),
                                 isotropic=gaussians.isotropic, dtype=gaussians.means.dtype)
        seeded.add(new)
        both.add(new)
    return seeded
