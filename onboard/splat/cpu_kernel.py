"""The CPU rasterizer: numba tile kernels with a hand-written backward.

Technology: numba (``cache=True``, ``parallel=True``). It compiles in the user's environment from
the wheel (no compiler toolchain on the drone, nothing to build at install), runs the same code in
float32 (speed) and float64 (gradcheck), and ``prange`` over tiles gives multi-threading without
write races: every pixel belongs to one tile, and the backward writes each tile's gradient of a
Gaussian into that (tile, Gaussian) pair's own slot, summed per Gaussian afterwards (no atomics).

Binning: 16x16 tiles; a Gaussian is listed in every tile of its box (``radii``) that
the ellipse where its alpha reaches 1/255 enters (exact for each opacity and orientation, and
tighter than the box); lists are in depth order (one global argsort, then a
counting sort into tiles).

Per tile, the loop runs over its Gaussians front to back and, inside, over the rows of the tile,
visiting in each row only the columns inside the Gaussian's alpha >= 1/255 ellipse (solved per
row), so no pixel pays an exponential for a Gaussian that cannot reach it. Same rules as
``reference.py``.
"""

from __future__ import annotations

import numba
import numpy as np
from numba import njit, prange

TILE = 16
ALPHA_MAX = 0.99
ALPHA_MIN = 1.0 / 255.0
T_MIN = 1e-4
PAIR_GRADS = 10  # du, dv, da, db, dc, dr, dg, db, dopacity, ddepth


@njit(cache=True)
def _tile_touches(u, v, a, b, c, opacity, x0, y0):
    """Whether the tile's pixel rectangle [x0, x0+15] x [y0, y0+15] reaches the ellipse where the Gaussian's
    alpha is at least 1/255: d^T conic d <= 2 ln(255 o), minimised exactly over the rectangle (center inside,
    else the best point of each edge: a 1-D quadratic, clamped)."""
    if opacity * 255.0 <= 1.0:
        return False
    limit = 2.0 * np.log(255.0 * opacity) + 1e-6
    lo_x, hi_x = x0 - u, x0 + TILE - 1.0 - u
    lo_y, hi_y = y0 - v, y0 + TILE - 1.0 - v
    if lo_x <= 0.0 <= hi_x and lo_y <= 0.0 <= hi_y:
        return True
    best = np.inf
    for dx in (lo_x, hi_x):  # vertical edges: minimise over dy
        dy = min(max(-b * dx / c, lo_y), hi_y)
        best = min(best, a * dx * dx + 2.0 * b * dx * dy + c * dy * dy)
    for dy in (lo_y, hi_y):  # horizontal edges: minimise over dx
        dx = min(max(-b * dy / a, lo_x), hi_x)
        best = min(best, a * dx * dx + 2.0 * b * dx * dy + c * dy * dy)
    return best <= limit


@njit(cache=True)
def _tile_range(u, v, r, tiles_x, tiles_y):
    return (max(0, int((u - r) // TILE)), min(tiles_x, int((u + r) // TILE) + 1),
            max(0, int((v - r) // TILE)), min(tiles_y, int((v + r) // TILE) + 1))


@njit(parallel=True, cache=True)
def bin_gaussians(means2d, conics, opacities, radii, order, width, height):
    """Tile lists: (offsets (T + 1,) int64, gaussian index per pair (P,) int32), tiles row-major, each list
    in ``order`` (depth order). Parallel over Gaussians (count, then write at prefix-sum offsets), then a
    stable counting sort of the pairs by tile."""
    tiles_x = (width + TILE - 1) // TILE
    tiles_y = (height + TILE - 1) // TILE
    n_tiles = tiles_x * tiles_y
    n = order.shape[0]
    counts = np.zeros(n + 1, np.int64)
    for k in prange(n):
        g = order[k]
        r = radii[g]
        if r <= 0:
            continue
        u, v = means2d[g, 0], means2d[g, 1]
        tx0, tx1, ty0, ty1 = _tile_range(u, v, r, tiles_x, tiles_y)
        m = 0
        for ty in range(ty0, ty1):
            for tx in range(tx0, tx1):
                m += _tile_touches(u, v, conics[g, 0], conics[g, 1], conics[g, 2], opacities[g], tx * TILE,
                                   ty * TILE)
        counts[k + 1] = m
    starts = np.cumsum(counts)
    pair_tile = np.empty(starts[-1], np.int32)
    pair_gauss = np.empty(starts[-1], np.int32)
    for k in prange(n):
        g = order[k]
        r = radii[g]
        if r <= 0:
            continue
        u, v = means2d[g, 0], means2d[g, 1]
        tx0, tx1, ty0, ty1 = _tile_range(u, v, r, tiles_x, tiles_y)
        j = starts[k]
        for ty in range(ty0, ty1):
            for tx in range(tx0, tx1):
                if _tile_touches(u, v, conics[g, 0], conics[g, 1], conics[g, 2], opacities[g], tx * TILE,
                                 ty * TILE):
                    pair_tile[j] = ty * tiles_x + tx
                    pair_gauss[j] = g
                    j += 1
    per_tile = np.zeros(n_tiles + 1, np.int64)
    for i in range(pair_tile.shape[0]):
        per_tile[pair_tile[i] + 1] += 1
    offsets = np.cumsum(per_tile)
    fill = offsets[:-1].copy()
    pairs = np.empty(pair_tile.shape[0], np.int32)
    for i in range(pair_tile.shape[0]):  # stable: pairs stay in depth order within a tile
        t = pair_tile[i]
        pairs[fill[t]] = pair_gauss[i]
        fill[t] += 1
    return offsets, pairs


@njit(cache=True, inline="always")
def _tile_bounds(tile, tiles_x, width, height):
    """Pixel bounds of a tile: (x0, y0, x_end, y_end), the ends clipped to the image."""
    x0 = (tile % tiles_x) * TILE
    y0 = (tile // tiles_x) * TILE
    return x0, y0, min(x0 + TILE, width), min(y0 + TILE, height)


@njit(cache=True)
def _constants(like):
    """(0.5, ALPHA_MAX, ALPHA_MIN, T_MIN, 1) in the dtype of the array ``like``."""
    c = np.array([0.5, ALPHA_MAX, ALPHA_MIN, T_MIN, 1.0]).astype(like.dtype)
    return c[0], c[1], c[2], c[3], c[4]


@njit(cache=True, inline="always")
def _row_range(v, a, b, c, limit, y0, y_end):
    """Rows [ya, yb) of the tile that the ellipse d^T conic d <= limit reaches: |dy| <= sqrt(limit a / det)."""
    det = a * c - b * b
    reach = np.sqrt(limit * a / det) + 1e-3 if det > 0 else 1e9
    return max(y0, int(np.ceil(v - reach))), min(y_end, int(np.floor(v + reach)) + 1)


@njit(cache=True, inline="always")
def _row_span(u, v, a, b, c, limit, y, x0):
    """Columns [lo, hi] (inclusive) of row y of the tile starting at x0 where d^T conic d <= limit
    (widened by 1e-3 px: the alpha test inside decides at the border); lo > hi when none."""
    dy = y - v
    disc = (b * dy) ** 2 - a * (c * dy * dy - limit)
    if disc < 0.0:
        return 1, 0
    root = np.sqrt(disc)
    lo = int(np.ceil(u + (-b * dy - root) / a - 1e-3))
    hi = int(np.floor(u + (-b * dy + root) / a + 1e-3))
    return max(lo, x0), min(hi, x0 + TILE - 1)


@njit(parallel=True, cache=True, fastmath=True)
def rasterize_forward(means2d, conics, colors, opacities, depths, offsets, pairs, width, height, background):
    """-> color (H, W, 3), depth (H, W), final transmittance (H, W), last contributing pair (H, W) int32
    (-1: none). Each Gaussian visits only the pixels of its alpha >= 1/255 ellipse, row by row."""
    dtype = means2d.dtype
    tiles_x = (width + TILE - 1) // TILE
    n_tiles = offsets.shape[0] - 1
    out_color = np.empty((height, width, 3), dtype)
    out_depth = np.empty((height, width), dtype)
    out_t = np.empty((height, width), dtype)
    out_last = np.empty((height, width), np.int32)
    # constants and pixel coordinates in the input's precision: float32 math stays float32 (expf)
    half, alpha_max, alpha_min, t_min, one = _constants(means2d)
    coords = np.arange(max(width, height)).astype(dtype)
    for tile in prange(n_tiles):
        x0, y0, x_end, y_end = _tile_bounds(tile, tiles_x, width, height)
        n = TILE * TILE
        T = np.ones(n, dtype)
        C = np.zeros((n, 3), dtype)
        D = np.zeros(n, dtype)
        last = np.full(n, -1, np.int32)
        done = np.zeros(n, np.bool_)
        remaining = (x_end - x0) * (y_end - y0)
        for k in range(offsets[tile], offsets[tile + 1]):
            if remaining == 0:
                break
            g = pairs[k]
            u, v = means2d[g, 0], means2d[g, 1]
            a, b, c = conics[g, 0], conics[g, 1], conics[g, 2]
            o = opacities[g]
            limit = 2.0 * np.log(255.0 * o)
            cr, cg, cb, z = colors[g, 0], colors[g, 1], colors[g, 2], depths[g]
            ya, yb = _row_range(v, a, b, c, limit, y0, y_end)
            for y in range(ya, yb):
                lo, hi = _row_span(u, v, a, b, c, limit, y, x0)
                dy = coords[y] - v
                for x in range(lo, min(hi + 1, x_end)):
                    p = (y - y0) * TILE + (x - x0)
                    if done[p]:
                        continue
                    dx = coords[x] - u
                    power = -half * (a * dx * dx + c * dy * dy) - b * dx * dy
                    if power > 0:
                        continue
                    alpha = min(alpha_max, o * np.exp(power))
                    if alpha < alpha_min:
                        continue
                    test_t = T[p] * (one - alpha)
                    if test_t < t_min:
                        done[p] = True
                        remaining -= 1
                        continue
                    w = alpha * T[p]
                    C[p, 0] += w * cr
                    C[p, 1] += w * cg
                    C[p, 2] += w * cb
                    D[p] += w * z
                    T[p] = test_t
                    last[p] = k
        for y in range(y0, y_end):
            for x in range(x0, x_end):
                p = (y - y0) * TILE + (x - x0)
                out_color[y, x, 0] = C[p, 0] + T[p] * background[0]
                out_color[y, x, 1] = C[p, 1] + T[p] * background[1]
                out_color[y, x, 2] = C[p, 2] + T[p] * background[2]
                out_depth[y, x] = D[p]
                out_t[y, x] = T[p]
                out_last[y, x] = last[p]
    return out_color, out_depth, out_t, out_last


@njit(parallel=True, cache=True, fastmath=True)
def rasterize_backward(means2d, conics, colors, opacities, depths, offsets, pairs, width, height, background,
                       final_t, last, grad_color, grad_depth, grad_silhouette):
    """Gradient of each (tile, Gaussian) pair -> (P, 10): du, dv, da, db, dc, dcolor (3), dopacity, ddepth.
    Back to front over the pixels each Gaussian reached in the forward (same ellipse rows)."""
    dtype = means2d.dtype
    tiles_x = (width + TILE - 1) // TILE
    n_tiles = offsets.shape[0] - 1
    out = np.zeros((pairs.shape[0], PAIR_GRADS), dtype)
    # constants and pixel coordinates in the input's precision: float32 math stays float32 (expf)
    half, alpha_max, alpha_min, t_min, one = _constants(means2d)
    coords = np.arange(max(width, height)).astype(dtype)
    for tile in prange(n_tiles):
        x0, y0, x_end, y_end = _tile_bounds(tile, tiles_x, width, height)
        n = TILE * TILE
        T = np.zeros(n, dtype)
        Tn = np.zeros(n, dtype)
        Sc = np.zeros((n, 3), dtype)
        Sd = np.zeros(n, dtype)
        gc = np.zeros((n, 3), dtype)
        gd = np.zeros(n, dtype)
        gs = np.zeros(n, dtype)
        lastp = np.full(n, -1, np.int64)
        tile_last = -1
        for y in range(y0, y_end):
            for x in range(x0, x_end):
                p = (y - y0) * TILE + (x - x0)
                T[p] = final_t[y, x]
                Tn[p] = final_t[y, x]
                Sc[p, 0] = T[p] * background[0]
                Sc[p, 1] = T[p] * background[1]
                Sc[p, 2] = T[p] * background[2]
                gc[p, 0], gc[p, 1], gc[p, 2] = grad_color[y, x, 0], grad_color[y, x, 1], grad_color[y, x, 2]
                gd[p] = grad_depth[y, x]
                gs[p] = grad_silhouette[y, x]
                lastp[p] = last[y, x]
                tile_last = max(tile_last, last[y, x])
        for k in range(tile_last, offsets[tile] - 1, -1):
            g = pairs[k]
            u, v = means2d[g, 0], means2d[g, 1]
            a, b, c = conics[g, 0], conics[g, 1], conics[g, 2]
            o = opacities[g]
            limit = 2.0 * np.log(255.0 * o)
            cr, cg, cb, z = colors[g, 0], colors[g, 1], colors[g, 2], depths[g]
            du = dv = da = db = dc = dr = dgg = dbb = do = dz = one - one  # in the input precision
            ya, yb = _row_range(v, a, b, c, limit, y0, y_end)
            for y in range(ya, yb):
                lo, hi = _row_span(u, v, a, b, c, limit, y, x0)
                dy = coords[y] - v
                for x in range(lo, min(hi + 1, x_end)):
                    p = (y - y0) * TILE + (x - x0)
                    if k > lastp[p]:
                        continue
                    dx = coords[x] - u
                    power = -half * (a * dx * dx + c * dy * dy) - b * dx * dy
                    if power > 0:
                        continue
                    G = np.exp(power)
                    raw = o * G
                    alpha = min(alpha_max, raw)
                    if alpha < alpha_min:
                        continue
                    inv = one / (one - alpha)
                    t_before = T[p] * inv  # transmittance before this Gaussian
                    T[p] = t_before
                    w = alpha * t_before
                    g0, g1, g2, gz = gc[p, 0], gc[p, 1], gc[p, 2], gd[p]
                    dr += g0 * w
                    dgg += g1 * w
                    dbb += g2 * w
                    dz += gz * w
                    # d(out)/d(alpha) = T c - (what is behind) / (1 - alpha); the silhouette: T_final / (1 - alpha)
                    dalpha = (t_before * (g0 * cr + g1 * cg + g2 * cb + gz * z)
                              - (g0 * Sc[p, 0] + g1 * Sc[p, 1] + g2 * Sc[p, 2] + gz * Sd[p] - gs[p] * Tn[p]) * inv)
                    Sc[p, 0] += w * cr
                    Sc[p, 1] += w * cg
                    Sc[p, 2] += w * cb
                    Sd[p] += w * z
                    if raw < alpha_max:
                        do += dalpha * G
                        dpower = dalpha * raw
                        # power = -0.5 (a dx^2 + c dy^2) - b dx dy, with dx = px - u
                        du += dpower * (a * dx + b * dy)
                        dv += dpower * (b * dx + c * dy)
                        da += dpower * (-half * dx * dx)
                        db += dpower * (-dx * dy)
                        dc += dpower * (-half * dy * dy)
            out[k, 0], out[k, 1], out[k, 2], out[k, 3], out[k, 4] = du, dv, da, db, dc
            out[k, 5], out[k, 6], out[k, 7], out[k, 8], out[k, 9] = dr, dgg, dbb, do, dz
    return out


@njit(cache=True)
def reduce_pairs(pair_grads, pairs, n_gaussians):
    """Sum the pair slots per Gaussian -> (N, 10)."""
    out = np.zeros((n_gaussians, PAIR_GRADS), pair_grads.dtype)
    for k in range(pairs.shape[0]):
        g = pairs[k]
        for j in range(PAIR_GRADS):
            out[g, j] += pair_grads[k, j]
    return out


def set_threads(threads: int) -> None:
    """Threads numba's prange uses (at most the cores numba found)."""
    numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
