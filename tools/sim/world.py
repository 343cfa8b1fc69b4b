"""A simulator world (geometry + materials) and how one camera view of it is rendered."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from onboard.geometry.camera import PinholeIntrinsics

from .raycast import render_view
from .textures import TextureAtlas

NEAR_M = 0.05
# Corners of a unit square, bottom four then top four: the 8 corners of a prism's bounding box.
_CORNER_X = np.array([-1, 1, 1, -1, -1, 1, 1, -1])
_CORNER_Y = np.array([-1, -1, 1, 1, -1, -1, 1, 1])


@dataclass
class Ground:
    """Height field (meters, rows = y) and the distance-to-route field that picks its material.

    ``materials`` (3, 7): road, sidewalk, elsewhere; ``limits`` (2,): distance thresholds (m).
    """

    heights: np.ndarray
    origin_xy: tuple[float, float]
    cell_m: float
    route_distance: np.ndarray
    route_origin_xy: tuple[float, float]
    route_cell_m: float
    materials: np.ndarray
    limits: np.ndarray

    def height_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear ground height (meters) at world xy (arrays of the same shape)."""
        ny, nx = self.heights.shape
        fx = np.clip((np.asarray(x) - self.origin_xy[0]) / self.cell_m, 0, nx - 1.000001)
        fy = np.clip((np.asarray(y) - self.origin_xy[1]) / self.cell_m, 0, ny - 1.000001)
        ix, iy = fx.astype(int), fy.astype(int)
        ax, ay = fx - ix, fy - iy
        h = self.heights
        return ((h[iy, ix] * (1 - ax) + h[iy, ix + 1] * ax) * (1 - ay)
                + (h[iy + 1, ix] * (1 - ax) + h[iy + 1, ix + 1] * ax) * ay)


@dataclass
class World:
    """Everything the ray caster needs. World frame: z up, meters.

    boxes (N, 9) and box_faces (N, 6), cylinders (M, 6), materials (K, 7): see raycast.py.
    """

    ground: Ground
    boxes: np.ndarray
    box_faces: np.ndarray
    cylinders: np.ndarray
    materials: np.ndarray
    atlas: TextureAtlas
    sun: np.ndarray
    ambient: float
    sky_horizon: np.ndarray
    sky_zenith: np.ndarray
    max_distance_m: float = 250.0

    def render(self, T_world_cam: np.ndarray, intr: PinholeIntrinsics) -> tuple[np.ndarray, np.ndarray]:
        """One view: linear RGB float32 (H, W, 3) in [0, 1], z-depth float32 (H, W) (0 = sky)."""
        T_cam_world = np.linalg.inv(T_world_cam)
        boxes, box_faces, box_rects = self._visible_boxes(T_cam_world, intr)
        cyls, cyl_rects = self._visible_cylinders(T_cam_world, intr)
        g = self.ground
        rgb, depth = render_view(
            np.ascontiguousarray(T_world_cam[:3, :3]), np.ascontiguousarray(T_world_cam[:3, 3]),
            intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height,
            boxes, box_faces, box_rects, cyls, cyl_rects,
            g.heights, g.origin_xy[0], g.origin_xy[1], g.cell_m,
            g.route_distance, g.route_origin_xy[0], g.route_origin_xy[1], g.route_cell_m,
            g.materials, g.limits, self.materials, self.atlas.data, self.atlas.info,
            self.sun, self.ambient, self.sky_horizon, self.sky_zenith, self.max_distance_m)
        return rgb, depth

    def _screen_rects(self, corners_world: np.ndarray, T_cam_world: np.ndarray,
                      intr: PinholeIntrinsics) -> tuple[np.ndarray, np.ndarray]:
        """corners (N, 8, 3) -> (keep mask (N,), rects (N, 4) umin umax vmin vmax, pixels)."""
        p = corners_world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        z = p[..., 2]
        behind = (z < NEAR_M).all(axis=1)
        crossing = (z < NEAR_M).any(axis=1) & ~behind
        zc = np.maximum(z, NEAR_M)
        u = intr.fx * p[..., 0] / zc + intr.cx
        v = intr.fy * p[..., 1] / zc + intr.cy
        rects = np.stack([u.min(1) - 1, u.max(1) + 1, v.min(1) - 1, v.max(1) + 1], axis=1)
        rects[crossing] = [-1e9, 1e9, -1e9, 1e9]
        far = np.linalg.norm(p, axis=2).min(axis=1) > self.max_distance_m
        off = ((rects[:, 1] < 0) | (rects[:, 0] > intr.width) | (rects[:, 3] < 0) | (rects[:, 2] > intr.height))
        keep = ~behind & ~far & ~off
        return keep, rects

    def _visible_boxes(self, T_cam_world, intr):
        b = self.boxes
        if len(b) == 0:
            return b, self.box_faces, np.zeros((0, 4))
        lx = _CORNER_X[None] * b[:, 4:5]
        ly = _CORNER_Y[None] * b[:, 5:6]
        cx = b[:, 0:1] + b[:, 2:3] * lx - b[:, 3:4] * ly
        cy = b[:, 1:2] + b[:, 3:4] * lx + b[:, 2:3] * ly
        cz = np.where(np.arange(8)[None] < 4, b[:, 6:7], b[:, 7:8])
        keep, rects = self._screen_rects(np.stack([cx, cy, cz], axis=2), T_cam_world, intr)
        keep |= b[:, 8] > 0.5  # a room seen from inside is always visible
        rects[b[:, 8] > 0.5] = [-1e9, 1e9, -1e9, 1e9]
        return (np.ascontiguousarray(b[keep]), np.ascontiguousarray(self.box_faces[keep]),
                np.ascontiguousarray(rects[keep]))

    def _visible_cylinders(self, T_cam_world, intr):
        c = self.cylinders
        if len(c) == 0:
            return c, np.zeros((0, 4))
        cx = c[:, 0:1] + _CORNER_X[None] * c[:, 2:3]
        cy = c[:, 1:2] + _CORNER_Y[None] * c[:, 2:3]
        cz = np.where(np.arange(8)[None] < 4, c[:, 3:4], c[:, 4:5])
        keep, rects = self._screen_rects(np.stack([cx, cy, cz], axis=2), T_cam_world, intr)
        return np.ascontiguousarray(c[keep]), np.ascontiguousarray(rects[keep])
