"""Numba ray caster of the simulator's worlds: a height-field ground, oriented boxes (buildings,
crates, posters, or a room seen from inside), vertical cylinders (poles, pillars) and the sky.

One primary ray per pixel, exact analytic intersections (Newton iterations on the smooth ground),
trilinear mip-mapped photographic textures with mirrored repeat, Lambert shading. Output: linear
RGB in [0, 1] and z-depth in meters (0 where the ray sees only sky).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

# Box rows: cx, cy, cos(yaw), sin(yaw), half_x, half_y, z0, z1, inside(0/1).
# Box face materials: 6 per box, in the order -x, +x, -y, +y, -z, +z (box-local axes).
# Cylinder rows: cx, cy, radius, z0, z1, material.
# Material rows: texture id, tint r, g, b, meters per texture width, u offset, v offset.
# Screen rects (per primitive, per frame): umin, umax, vmin, vmax in pixels.


@njit(cache=True, inline="always")
def _mirror(i, n):
    m = i % (2 * n)
    return m if m < n else 2 * n - 1 - m


@njit(cache=True, inline="always")
def _bilinear(tex, off, w, h, u, v):
    x = u * w - 0.5
    y = v * w - 0.5
    x0 = math.floor(x)
    y0 = math.floor(y)
    ax = x - x0
    ay = y - y0
    ix0 = _mirror(int(x0), w)
    ix1 = _mirror(int(x0) + 1, w)
    iy0 = _mirror(int(y0), h)
    iy1 = _mirror(int(y0) + 1, h)
    r = 0.0
    g = 0.0
    b = 0.0
    for k in range(4):
        ix = ix0 if (k & 1) == 0 else ix1
        iy = iy0 if (k & 2) == 0 else iy1
        wx = (1.0 - ax) if (k & 1) == 0 else ax
        wy = (1.0 - ay) if (k & 2) == 0 else ay
        p = off + (iy * w + ix) * 3
        wk = wx * wy
        r += wk * tex[p]
        g += wk * tex[p + 1]
        b += wk * tex[p + 2]
    return r, g, b


@njit(cache=True, inline="always")
def _sample(tex, info, mat, u_m, v_m, footprint_m):
    """Texture color at surface coordinates (meters) with a pixel footprint (meters)."""
    tid = int(mat[0])
    scale = mat[4]
    u = u_m / scale + mat[5]
    v = v_m / scale + mat[6]
    w0 = info[tid, 0, 1]
    texels = footprint_m / scale * w0
    level = math.log2(texels) if texels > 1.0 else 0.0
    l0 = int(level)
    if l0 > info.shape[1] - 2:
        l0 = info.shape[1] - 2
        level = float(l0)
    a = level - l0
    r0, g0, b0 = _bilinear(tex, info[tid, l0, 0], info[tid, l0, 1], info[tid, l0, 2], u, v)
    if a > 0.01:
        r1, g1, b1 = _bilinear(tex, info[tid, l0 + 1, 0], info[tid, l0 + 1, 1], info[tid, l0 + 1, 2], u, v)
        r0 += a * (r1 - r0)
        g0 += a * (g1 - g0)
        b0 += a * (b1 - b0)
    return r0 * mat[1], g0 * mat[2], b0 * mat[3]


@njit(cache=True, inline="always")
def _grid_bilinear(grid, x0, y0, cell, x, y):
    """Bilinear value and gradient of a regular grid (rows = y) at world (x, y), clamped at the border."""
    ny, nx = grid.shape
    fx = (x - x0) / cell
    fy = (y - y0) / cell
    fx = min(max(fx, 0.0), nx - 1.000001)
    fy = min(max(fy, 0.0), ny - 1.000001)
    ix = int(fx)
    iy = int(fy)
    ax = fx - ix
    ay = fy - iy
    h00 = grid[iy, ix]
    h01 = grid[iy, ix + 1]
    h10 = grid[iy + 1, ix]
    h11 = grid[iy + 1, ix + 1]
    val = (h00 * (1 - ax) + h01 * ax) * (1 - ay) + (h10 * (1 - ax) + h11 * ax) * ay
    gx = ((h01 - h00) * (1 - ay) + (h11 - h10) * ay) / cell
    gy = ((h10 - h00) * (1 - ax) + (h11 - h01) * ax) / cell
    return val, gx, gy


@njit(cache=True, inline="always")
def _ground_hit(heights, g0x, g0y, gcell, ox, oy, oz, dx, dy, dz, tmax):
    h, _, _ = _grid_bilinear(heights, g0x, g0y, gcell, ox, oy)
    above = oz - h
    if above <= 0.0:
        return -1.0
    t = above / -dz if dz < -1e-9 else tmax
    if t > tmax:
        t = tmax
    f = 1.0
    for _ in range(12):
        h, gx, gy = _grid_bilinear(heights, g0x, g0y, gcell, ox + t * dx, oy + t * dy)
        f = oz + t * dz - h
        if abs(f) < 1e-5:
            break
        fp = dz - (gx * dx + gy * dy)
        if fp > -1e-9:
            return -1.0
        t -= f / fp
        if t <= 0.0:
            return -1.0
    if abs(f) > 1e-3 or t > 1.5 * tmax:
        return -1.0
    return t


@njit(cache=True, parallel=True, fastmath=True, nogil=True)
def render_view(R, t, fx, fy, cx, cy, width, height,
                boxes, box_faces, box_rects, cyls, cyl_rects,
                heights, g0x, g0y, gcell, road_dist, d0x, d0y, dcell, ground_mats, ground_limits,
                mats, tex, tex_info, sun, ambient, sky_horizon, sky_zenith, tmax):
    """Render one pinhole view. R (3, 3), t (3,): T_world_cam. Returns rgb (H, W, 3), depth (H, W)."""
    rgb = np.empty((height, width, 3), np.float32)
    depth = np.zeros((height, width), np.float32)
    nb = boxes.shape[0]
    nc = cyls.shape[0]
    for v in prange(height):
        for u in range(width):
            xn = (u - cx) / fx
            yn = (v - cy) / fy
            dx = R[0, 0] * xn + R[0, 1] * yn + R[0, 2]
            dy = R[1, 0] * xn + R[1, 1] * yn + R[1, 2]
            dz = R[2, 0] * xn + R[2, 1] * yn + R[2, 2]
            ox = t[0]
            oy = t[1]
            oz = t[2]
            best = tmax
            kind = 0  # 0 sky, 1 ground, 2 box, 3 cylinder
            idx = -1
            face = 0
            for i in range(nb):
                if u < box_rects[i, 0] or u > box_rects[i, 1] or v < box_rects[i, 2] or v > box_rects[i, 3]:
                    continue
                c = boxes[i, 2]
                s = boxes[i, 3]
                px = c * (ox - boxes[i, 0]) + s * (oy - boxes[i, 1])
                py = -s * (ox - boxes[i, 0]) + c * (oy - boxes[i, 1])
                lx = c * dx + s * dy
                ly = -s * dx + c * dy
                tn = -1e30
                tf = 1e30
                an = 0
                af = 0
                for ax in range(3):
                    if ax == 0:
                        o = px
                        d = lx
                        lo = -boxes[i, 4]
                        hi = boxes[i, 4]
                    elif ax == 1:
                        o = py
                        d = ly
                        lo = -boxes[i, 5]
                        hi = boxes[i, 5]
                    else:
                        o = oz
                        d = dz
                        lo = boxes[i, 6]
                        hi = boxes[i, 7]
                    if abs(d) < 1e-12:
                        if o < lo or o > hi:
                            tn = 1e30
                        continue
                    t1 = (lo - o) / d
                    t2 = (hi - o) / d
                    side_near = 0 if d > 0 else 1
                    if t1 > t2:
                        t1, t2 = t2, t1
                    if t1 > tn:
                        tn = t1
                        an = ax * 2 + side_near
                    if t2 < tf:
                        tf = t2
                        af = ax * 2 + (1 - side_near)
                if tn > tf:
                    continue
                if boxes[i, 8] > 0.5:
                    th = tf
                    fc = af
                else:
                    th = tn
                    fc = an
                if 1e-4 < th < best:
                    best = th
                    kind = 2
                    idx = i
                    face = fc
            for i in range(nc):
                if u < cyl_rects[i, 0] or u > cyl_rects[i, 1] or v < cyl_rects[i, 2] or v > cyl_rects[i, 3]:
                    continue
                qx = ox - cyls[i, 0]
                qy = oy - cyls[i, 1]
                a = dx * dx + dy * dy
                if a < 1e-12:
                    continue
                b = 2.0 * (qx * dx + qy * dy)
                cc = qx * qx + qy * qy - cyls[i, 2] * cyls[i, 2]
                disc = b * b - 4.0 * a * cc
                if disc < 0.0:
                    continue
                th = (-b - math.sqrt(disc)) / (2.0 * a)
                z = oz + th * dz
                if 1e-4 < th < best and cyls[i, 3] <= z <= cyls[i, 4]:
                    best = th
                    kind = 3
                    idx = i
            tg = _ground_hit(heights, g0x, g0y, gcell, ox, oy, oz, dx, dy, dz, tmax)
            if 0.0 < tg < best:
                best = tg
                kind = 1
            ray_len = math.sqrt(dx * dx + dy * dy + dz * dz)
            if kind == 0:
                e = dz / ray_len
                e = 0.0 if e < 0.0 else e
                rgb[v, u, 0] = sky_horizon[0] + e * (sky_zenith[0] - sky_horizon[0])
                rgb[v, u, 1] = sky_horizon[1] + e * (sky_zenith[1] - sky_horizon[1])
                rgb[v, u, 2] = sky_horizon[2] + e * (sky_zenith[2] - sky_horizon[2])
                continue
            hx = ox + best * dx
            hy = oy + best * dy
            hz = oz + best * dz
            if kind == 1:
                _, gx, gy = _grid_bilinear(heights, g0x, g0y, gcell, hx, hy)
                inv = 1.0 / math.sqrt(gx * gx + gy * gy + 1.0)
                nx = -gx * inv
                ny = -gy * inv
                nz = inv
                rd, _, _ = _grid_bilinear(road_dist, d0x, d0y, dcell, hx, hy)
                m = 2
                if rd < ground_limits[0]:
                    m = 0
                elif rd < ground_limits[1]:
                    m = 1
                mat = ground_mats[m]
                su = hx
                sv = hy
            elif kind == 2:
                c = boxes[idx, 2]
                s = boxes[idx, 3]
                px = c * (hx - boxes[idx, 0]) + s * (hy - boxes[idx, 1]) + boxes[idx, 4]
                py = -s * (hx - boxes[idx, 0]) + c * (hy - boxes[idx, 1]) + boxes[idx, 5]
                pz = boxes[idx, 7] - hz  # texture rows run downward
                sign = 1.0 if (face & 1) == 1 else -1.0
                if boxes[idx, 8] > 0.5:
                    sign = -sign
                ax = face >> 1
                nz = 0.0
                if ax == 0:
                    nx = c * sign
                    ny = s * sign
                    su = py
                    sv = pz
                elif ax == 1:
                    nx = -s * sign
                    ny = c * sign
                    su = px
                    sv = pz
                else:
                    nx = 0.0
                    ny = 0.0
                    nz = sign
                    su = px
                    sv = py
                mat = mats[box_faces[idx, face]]
            else:
                nx = (hx - cyls[idx, 0]) / cyls[idx, 2]
                ny = (hy - cyls[idx, 1]) / cyls[idx, 2]
                nz = 0.0
                su = math.atan2(ny, nx) * cyls[idx, 2]
                sv = cyls[idx, 4] - hz
                mat = mats[int(cyls[idx, 5])]
            cos_in = abs(nx * dx + ny * dy + nz * dz) / ray_len
            if cos_in < 0.25:
                cos_in = 0.25
            footprint = best * ray_len / fx / cos_in
            r, g, b = _sample(tex, tex_info, mat, su, sv, footprint)
            lam = nx * sun[0] + ny * sun[1] + nz * sun[2]
            shade = ambient + (1.0 - ambient) * (lam if lam > 0.0 else 0.0)
            rgb[v, u, 0] = r * shade
            rgb[v, u, 1] = g * shade
            rgb[v, u, 2] = b * shade
            depth[v, u] = best
    return rgb, depth
