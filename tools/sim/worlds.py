"""Procedural worlds built around a trajectory, deterministic for a seed.

- ``urban`` (KITTI-like): a ground that follows the route's height, a road along the route with
  sidewalks and grass beyond, building blocks on both sides with posters, street poles, sky.
- ``indoor`` (EuRoC-like): a room enclosing the flight, textured walls and ceiling, posters on the
  walls, crates on the floor, pillars.
Nothing is placed within a safety distance of the trajectory.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from .textures import TextureAtlas
from .world import Ground, World

FACADES = ("brick", "gravel", "camera", "brick", "grass")
POSTERS = ("coffee", "chelsea", "astronaut", "rocket", "hubble_deep_field", "camera")


class _Materials:
    """Collects material rows (texture id, tint rgb, meters per texture width, u/v offsets)."""

    def __init__(self, atlas: TextureAtlas, rng: np.random.Generator):
        self.atlas, self.rng, self.rows = atlas, rng, []

    def row(self, texture: str, tint=(1.0, 1.0, 1.0), scale_m: float = 4.0) -> list[float]:
        """A material row with a random texture offset (not added to the table)."""
        return [self.atlas.id(texture), *tint, scale_m, *self.rng.uniform(0, 4, 2)]

    def add(self, texture: str, tint=(1.0, 1.0, 1.0), scale_m: float = 4.0) -> int:
        """Add a material to the table; returns its index."""
        self.rows.append(self.row(texture, tint, scale_m))
        return len(self.rows) - 1

    def array(self) -> np.ndarray:
        return np.array(self.rows, dtype=np.float64).reshape(-1, 7)


def densify(path_xyz: np.ndarray, step_m: float = 1.0) -> np.ndarray:
    """Resample a polyline (N, 3) every ``step_m`` meters of arc length."""
    seg = np.linalg.norm(np.diff(path_xyz, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    q = np.arange(0.0, s[-1] + 1e-9, step_m) if s[-1] > 0 else np.array([0.0])
    return np.stack([np.interp(q, s, path_xyz[:, k]) for k in range(3)], axis=1)


def box_distance(points: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Euclidean distance (M,) from points (M, 3) to an oriented box row (see raycast.py)."""
    c, s = box[2], box[3]
    dx, dy = points[:, 0] - box[0], points[:, 1] - box[1]
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    zc, hz = 0.5 * (box[6] + box[7]), 0.5 * (box[7] - box[6])
    q = np.maximum(np.abs(np.stack([lx, ly, points[:, 2] - zc], axis=1)) - [box[4], box[5], hz], 0.0)
    return np.linalg.norm(q, axis=1)


def _box(cx, cy, yaw, hx, hy, z0, z1, inside=False) -> np.ndarray:
    return np.array([cx, cy, np.cos(yaw), np.sin(yaw), hx, hy, z0, z1, 1.0 if inside else 0.0])


def _ground_grid(xy: np.ndarray, z: np.ndarray, lo: np.ndarray, hi: np.ndarray, cell: float,
                 sigma_m: float) -> tuple[np.ndarray, tuple[float, float]]:
    """Smooth height field through scattered samples, blending to the large-scale mean far away."""
    nx, ny = (np.ceil((hi - lo) / cell).astype(int) + 1)
    ix = np.clip(((xy[:, 0] - lo[0]) / cell).round().astype(int), 0, nx - 1)
    iy = np.clip(((xy[:, 1] - lo[1]) / cell).round().astype(int), 0, ny - 1)
    sums, counts = np.zeros((ny, nx)), np.zeros((ny, nx))
    np.add.at(sums, (iy, ix), z)
    np.add.at(counts, (iy, ix), 1.0)
    s1, c1 = (ndimage.gaussian_filter(a, sigma_m / cell, mode="nearest") for a in (sums, counts))
    s2, c2 = (ndimage.gaussian_filter(a, 8 * sigma_m / cell, mode="nearest") for a in (sums, counts))
    far_mean = np.where(c2 > 1e-12, s2 / np.maximum(c2, 1e-12), z.mean())
    lam = 1e-3 * c1.max()
    return ((s1 + lam * far_mean) / (c1 + lam)).astype(np.float64), (float(lo[0]), float(lo[1]))


def _route_distance(xy: np.ndarray, lo: np.ndarray, hi: np.ndarray, cell: float):
    nx, ny = (np.ceil((hi - lo) / cell).astype(int) + 1)
    mask = np.ones((ny, nx), bool)
    ix = np.clip(((xy[:, 0] - lo[0]) / cell).round().astype(int), 0, nx - 1)
    iy = np.clip(((xy[:, 1] - lo[1]) / cell).round().astype(int), 0, ny - 1)
    mask[iy, ix] = False
    return ndimage.distance_transform_edt(mask) * cell, (float(lo[0]), float(lo[1]))


def build_urban(path_xyz: np.ndarray, camera_height_m: float, atlas: TextureAtlas, seed: int) -> World:
    """KITTI-like street world around a camera path (N, 3), z up; the ground sits
    ``camera_height_m`` under the path."""
    rng = np.random.default_rng(seed)
    mats = _Materials(atlas, rng)
    dense = densify(path_xyz, 1.0)
    lo, hi = dense[:, :2].min(0) - 160.0, dense[:, :2].max(0) + 160.0
    heights, h_origin = _ground_grid(dense[:, :2], dense[:, 2] - camera_height_m, lo, hi, 2.0, 12.0)
    dist, d_origin = _route_distance(dense[:, :2], lo, hi, 1.0)
    ground_mats = np.array([
        mats.row("gravel", (0.55, 0.55, 0.58), 3.0),
        mats.row("brick", (0.85, 0.8, 0.75), 2.5),
        mats.row("grass", (0.55, 0.8, 0.4), 4.0),
    ])
    ground = Ground(heights, h_origin, 2.0, dist, d_origin, 1.0, ground_mats, np.array([4.5, 7.0]))

    boxes, faces, cyls = [], [], []
    heading = np.gradient(dense[:, :2], axis=0)
    heading /= np.maximum(np.linalg.norm(heading, axis=1, keepdims=True), 1e-9)
    s = 0.0
    while s < len(dense):
        i = int(s)
        hdg = np.arctan2(heading[i, 1], heading[i, 0])
        left = np.array([-heading[i, 1], heading[i, 0]])
        for side in (-1.0, 1.0):
            if rng.random() < 0.85:
                w, d, h = rng.uniform(8, 18), rng.uniform(8, 14), rng.uniform(6, 22)
                setback = rng.uniform(9.0, 14.0)
                c = dense[i, :2] + side * left * (setback + d / 2)
                probe = _box(c[0], c[1], hdg, w / 2, d / 2, -1e4, 1e4)
                if box_distance(np.c_[dense[:, :2], np.zeros(len(dense))], probe).min() > 8.0:
                    zg = ground.height_at(c[0] + np.array([-w, w, 0]) / 2, c[1] + np.array([-d, d, 0]) / 2)
                    z0 = float(zg.min()) - 1.0
                    boxes.append(_box(c[0], c[1], hdg, w / 2, d / 2, z0, float(zg.max()) + h))
                    tint = tuple(rng.uniform(0.55, 1.0, 3))
                    wall = mats.add(FACADES[rng.integers(len(FACADES))], tint, rng.uniform(3.0, 6.0))
                    roof = mats.add("gravel", (0.4, 0.4, 0.42), 4.0)
                    faces.append([wall, wall, wall, wall, roof, roof])
                    if rng.random() < 0.6:  # a poster on the road-facing facade
                        pw, ph = rng.uniform(2.5, 5.0), rng.uniform(1.8, 3.5)
                        pc = c - side * left * (d / 2 + 0.06)
                        pz = float(ground.height_at(np.array([pc[0]]), np.array([pc[1]]))[0]) + rng.uniform(1.5, 4.0)
                        boxes.append(_box(pc[0], pc[1], hdg, pw / 2, 0.06, pz, pz + ph))
                        pm = mats.add(POSTERS[rng.integers(len(POSTERS))], (1.0, 1.0, 1.0), pw)
                        mats.rows[pm][5:7] = [0.0, 0.0]
                        faces.append([pm] * 6)
            if rng.random() < 0.5:  # a street pole
                p = dense[i, :2] + side * left * rng.uniform(6.2, 7.0)
                if np.linalg.norm(dense[:, :2] - p, axis=1).min() > 5.5:
                    zg = float(ground.height_at(np.array([p[0]]), np.array([p[1]]))[0])
                    pole = mats.add("gravel", (0.5, 0.5, 0.55), 1.0)
                    cyls.append([p[0], p[1], rng.uniform(0.12, 0.2), zg - 0.5, zg + rng.uniform(4.0, 7.0), pole])
        s += rng.uniform(10.0, 22.0)
    return World(ground, np.array(boxes).reshape(-1, 9), np.array(faces, np.int32).reshape(-1, 6),
                 np.array(cyls, np.float64).reshape(-1, 6), mats.array(), atlas,
                 sun=_unit([0.35, 0.25, 0.85]), ambient=0.45,
                 sky_horizon=np.array([0.86, 0.9, 0.95]), sky_zenith=np.array([0.42, 0.6, 0.9]))


def build_indoor(path_xyz: np.ndarray, atlas: TextureAtlas, seed: int) -> World:
    """EuRoC-like room enclosing a flight path (N, 3), floor at z = 0."""
    rng = np.random.default_rng(seed)
    mats = _Materials(atlas, rng)
    dense = densify(path_xyz, 0.1)
    lo, hi = dense[:, :2].min(0) - 2.5, dense[:, :2].max(0) + 2.5
    ceiling = max(3.5, float(dense[:, 2].max()) + 1.2)
    center, half = (lo + hi) / 2, (hi - lo) / 2
    floor = mats.row("gravel", (0.8, 0.75, 0.7), 1.5)
    ground = Ground(np.zeros((2, 2)), (float(lo[0]) - 1, float(lo[1]) - 1), float(max(hi - lo)) + 2,
                    np.full((2, 2), 1e3), (float(lo[0]) - 1, float(lo[1]) - 1), float(max(hi - lo)) + 2,
                    np.array([floor, floor, floor]), np.array([-1.0, -1.0]))
    walls = [mats.add(t, tuple(rng.uniform(0.6, 1.0, 3)), rng.uniform(1.5, 3.0))
             for t in ("brick", "camera", "brick", "gravel")]
    ceil_m = mats.add("gravel", (0.9, 0.9, 0.9), 2.0)
    boxes = [_box(center[0], center[1], 0.0, half[0], half[1], -0.02, ceiling, inside=True)]
    faces = [walls + [ceil_m, ceil_m]]

    def clear(box: np.ndarray, margin: float) -> bool:
        return box_distance(dense, box).min() > margin

    for _ in range(14):  # posters on the walls
        wall = rng.integers(4)
        pw, ph = rng.uniform(0.8, 1.8), rng.uniform(0.6, 1.4)
        z0 = rng.uniform(0.3, ceiling - ph - 0.3)
        if wall < 2:
            x = center[0] + (half[0] - 0.03) * (1 if wall else -1)
            y = rng.uniform(lo[1] + pw, hi[1] - pw)
            b = _box(x, y, 0.0, 0.03, pw / 2, z0, z0 + ph)
        else:
            x = rng.uniform(lo[0] + pw, hi[0] - pw)
            y = center[1] + (half[1] - 0.03) * (1 if wall == 3 else -1)
            b = _box(x, y, 0.0, pw / 2, 0.03, z0, z0 + ph)
        if clear(b, 0.5):
            pm = mats.add(POSTERS[rng.integers(len(POSTERS))], (1.0, 1.0, 1.0), pw)
            mats.rows[pm][5:7] = [0.0, 0.0]
            boxes.append(b)
            faces.append([pm] * 6)
    for _ in range(40):  # crates on the floor
        if len(boxes) > 30:
            break
        sz = rng.uniform(0.4, 1.1, 3)
        c = rng.uniform(lo + 0.6, hi - 0.6)
        b = _box(c[0], c[1], rng.uniform(0, np.pi), sz[0] / 2, sz[1] / 2, 0.0, sz[2])
        if clear(b, 0.6):
            m = mats.add(("camera", "brick", "coffee", "gravel", "chelsea")[rng.integers(5)],
                         tuple(rng.uniform(0.6, 1.0, 3)), rng.uniform(0.6, 1.2))
            boxes.append(b)
            faces.append([m] * 6)
    cyls = []
    for _ in range(20):  # pillars
        if len(cyls) >= 3:
            break
        c = rng.uniform(lo + 0.5, hi - 0.5)
        r = rng.uniform(0.15, 0.3)
        if np.linalg.norm(dense[:, :2] - c, axis=1).min() > r + 0.8:
            cyls.append([c[0], c[1], r, 0.0, ceiling, mats.add("brick", (0.9, 0.85, 0.8), 1.0)])
    return World(ground, np.array(boxes), np.array(faces, np.int32), np.array(cyls, np.float64).reshape(-1, 6),
                 mats.array(), atlas, sun=_unit([0.3, 0.2, 0.93]), ambient=0.6,
                 sky_horizon=np.array([0.8, 0.8, 0.8]), sky_zenith=np.array([0.8, 0.8, 0.8]), max_distance_m=60.0)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)
