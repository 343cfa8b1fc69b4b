"""The CPU rasterizer: numba tile kernels with a hand-written backward.

Technology: numba (``cache=True``, ``parallel=True``). It compiles in the user's environment from
the wheel (no compiler toolchain on the drone, nothing to build at install), runs the same code in
float32 (speed) and float64 (gradcheck), and ``prange`` over tiles gives multi-threading without
write races: every pixel belongs to one tile, and the backward writes each tile's gradient of a
Gaussian into that (tile, Gaussian) pair's own slot, summed per Gaussian afterwards (no atomics).
Each thread takes a run of consecutive tiles with an equal share of the pairs (``_tile_parts``), not of
the tiles: under an empty sky equal numbers of tiles left one thread idle.

Binning: 16x16 tiles; a Gaussian is listed in every tile of its box (``radii``) that the ellipse where
its alpha reaches 1/255 enters (exact for each opacity and orientation, and tighter than the box: per row
of tiles, the ellipse's x extent over the band of rows); lists are in depth order (one global argsort;
the Gaussians are read in index order and write their slots at their depth rank, then a counting sort
into tiles).

Per tile, the loop runs over its Gaussians front to back and, inside, over the blocks of the tile (two rows of one
8-pixel half: 16 lanes that LLVM vectorizes, two AVX2 vectors) that the Gaussian's alpha >= 1/255 ellipse reaches,
skipping a block whose pixels have all saturated, in front of the Gaussian (both kernels: each pixel's stop, the
pair before which it saturated, is a plane of the tile's state and the forward's output). The ellipse covers ~40 %
of a 16-pixel row on average: blocks take ~30 % fewer steps than the whole rows the kernels stepped over before (and
testing each row's span against the tile cost more than the rows it skipped). In a block the alpha test decides each
pixel: every test is a select, not a branch, the pixel state is indexed without negative-index wrap-around
(unsigned), the float32 exponential is a polynomial (``exp_neg``; a call to expf would keep the loop scalar), and
the backward keeps seven sums per lane and pair, added up once per pair. Same rules as ``reference.py``: the alpha
test decides every pixel.
"""

from __future__ import annotations

import numba
import numpy as np
from llvmlite import ir
from numba import njit, prange
from numba.extending import intrinsic, overload

TILE = 16
ALPHA_MAX = 0.99
ALPHA_MIN = 1.0 / 255.0
T_MIN = 1e-4
PAIR_GRADS = 10  # du, dv, da, db, dc, dr, dg, db, dopacity, ddepth
MAX_TILE_PAIRS_FLOAT32 = 2 ** 24  # the kernels hold a pair's place in its tile's list as a float: exact below


# exp(x) for x <= 0 in the kernels. float64 (gradcheck, the reference comparison) calls np.exp; float32 uses
# a polynomial, because a call to expf is what keeps LLVM from vectorizing the 16-pixel rows. Only
# x >= ln(1/255) ~ -5.54 matters (a smaller exponent gives alpha < 1/255, which is not drawn), so x is clamped
# at -6 (e^-6 < 1/255 still). e^x = 2^t, t = x log2(e) = n + f with n = floor(t + 1/2), |f| <= 1/2: 2^f is the
# degree-5 Chebyshev interpolant, and 2^n is added to its exponent bits (``_times_pow2``): 11 operations,
# relative error < 7e-7 in float32. (Before: (e^(x/4))^4 with a degree-8 polynomial, 12 operations in one chain
# of dependent ones; this is 2-7 % faster in the kernels on an AVX2 machine.)
_F32 = np.float32
_EXP_FLOOR, _LOG2E, _HALF = _F32(-6.0), _F32(np.log2(np.e)), _F32(0.5)
_EXP2_5, _EXP2_4, _EXP2_3, _EXP2_2, _EXP2_1, _EXP2_0 = (_F32(c) for c in np.polynomial.Chebyshev.interpolate(
    lambda f: 2.0 ** f, 5, domain=[-0.5, 0.5]).convert(
    kind=np.polynomial.Polynomial, domain=[-1, 1], window=[-1, 1]).coef[::-1])  # plain monomials in f


@intrinsic
def _times_pow2(typingctx, p, n):
    """p 2^n for a float32 p and an int32 n, by adding n to p's exponent bits (p and the result normal)."""
    def codegen(context, builder, signature, args):
        value, k = args
        i32 = ir.IntType(32)
        bits = builder.add(builder.bitcast(value, i32), builder.shl(k, ir.Constant(i32, 23)))
        return builder.bitcast(bits, value.type)

    if p != numba.types.float32 or n != numba.types.int32:
        return None
    return p(p, n), codegen


def exp_neg(x):
    """e^x for x <= 0, in the precision of x (jit-only: see the overload)."""
    return np.exp(x)


@overload(exp_neg, inline="always")
def _exp_neg_overload(x):
    if x != numba.types.float32:
        return lambda x: np.exp(x)

    def exp_neg_f32(x):
        t = max(x, _EXP_FLOOR) * _LOG2E
        n = np.floor(t + _HALF)
        f = t - n
        e = ((((_EXP2_5 * f + _EXP2_4) * f + _EXP2_3) * f + _EXP2_2) * f + _EXP2_1) * f + _EXP2_0
        return _times_pow2(e, np.int32(n))

    return exp_neg_f32


@intrinsic
def opaque(typingctx, x):
    """``x`` unchanged, as a value LLVM cannot see through (an empty inline asm on its bits; x: a float).

    The kernels keep a pixel's state with unconditional stores of an arithmetic update (``t * (1 - alpha)``,
    with alpha 0 where the pair does not apply). With a literal 0 or 1 LLVM folds that back into "the new value
    or the old", and stores it with masked stores (vmaskmovps), which are microcoded on AMD's Zen cores (there the
    forward took 12-17 % and the backward 18-22 % longer with them); with the constants opaque, plain vector stores
    remain. The asm's operand is a general-purpose register ("=r,0"), which x86-64 and AArch64 both have; only
    x86-64 has been run here."""
    def codegen(context, builder, signature, args):
        (value,) = args
        bits = ir.IntType(value.type.get_abi_size(context.target_data) * 8)
        asm = ir.InlineAsm(ir.FunctionType(bits, [bits]), "", "=r,0")
        return builder.bitcast(builder.call(asm, [builder.bitcast(value, bits)]), value.type)

    return x(x), codegen


def alpha_limits(opacities: np.ndarray) -> np.ndarray:
    """(N,) opacities -> (N,) 2 ln(255 o), in their dtype: alpha = o exp(-d^T conic d / 2) reaches 1/255 where
    d^T conic d <= limit (0 where o <= 1/255: such a Gaussian is never drawn). Taken once per render for the kernels
    (a scalar log per pair cost ~5 ms at 200k Gaussians)."""
    return (2 * np.log(np.maximum(255 * opacities, 1))).astype(opacities.dtype, copy=False)


@njit(cache=True, inline="always")
def _band_span(u, v, a, b, c, limit, y0):
    """Pixel x range [xl, xr] of the ellipse d^T conic d <= limit (where the Gaussian's alpha is at least 1/255:
    ``alpha_limits``) within the rows y0 .. y0 + 15 (empty: xl > xr). Exact: the ellipse's x extent over the
    band of rows is at the band's edge or at the ellipse's leftmost / rightmost point, whichever lies in the band."""
    det = a * c - b * b
    reach = np.sqrt(limit * a / det)  # the ellipse's vertical half-extent
    d0, d1 = max(y0 - v, -reach), min(y0 + TILE - 1.0 - v, reach)
    if d0 > d1:
        return np.inf, -np.inf
    dy_left = b * np.sqrt(limit / (c * det))  # dy of the leftmost point (the rightmost's is -dy_left)
    dl, dr = min(max(dy_left, d0), d1), min(max(-dy_left, d0), d1)
    xl = (-b * dl - np.sqrt(max(limit * a - det * dl * dl, 0.0))) / a
    xr = (-b * dr + np.sqrt(max(limit * a - det * dr * dr, 0.0))) / a
    return u + xl, u + xr


@njit(cache=True)
def _tile_range(u, v, r, tiles_x, tiles_y):
    return (max(0, int((u - r) // TILE)), min(tiles_x, int((u + r) // TILE) + 1),
            max(0, int((v - r) // TILE)), min(tiles_y, int((v + r) // TILE) + 1))


@njit(parallel=True, cache=True)
def bin_gaussians(means2d, conics, limits, radii, order, width, height, parts):
    """Tile lists: (offsets (T + 1,) int64, gaussian index per pair (P,) int32), tiles row-major, each list
    in ``order`` (depth order). Parallel over Gaussians: each gets a slot per tile of its box (prefix sums),
    fills the tiles its ellipse touches, then a stable counting sort of the pairs by tile, in parallel parts."""
    tiles_x = (width + TILE - 1) // TILE
    tiles_y = (height + TILE - 1) // TILE
    n_tiles = tiles_x * tiles_y
    n = order.shape[0]
    # the Gaussians are read in index order (depth order would be a random walk through memory), each writing its
    # slots at its rank in the depth order
    rank = np.empty(n, np.int64)
    for k in prange(n):
        rank[order[k]] = k
    box = np.zeros(n + 1, np.int64)
    for g in prange(n):
        if radii[g] > 0 and limits[g] > 0:
            tx0, tx1, ty0, ty1 = _tile_range(means2d[g, 0], means2d[g, 1], radii[g], tiles_x, tiles_y)
            box[rank[g] + 1] = max(0, tx1 - tx0) * max(0, ty1 - ty0)
    starts = np.cumsum(box)
    pair_tile = np.full(starts[-1], -1, np.int32)  # -1: a tile of the box that the ellipse misses
    pair_gauss = np.empty(starts[-1], np.int32)
    for g in prange(n):
        j = starts[rank[g]]
        if starts[rank[g] + 1] == j:
            continue
        u, v = means2d[g, 0], means2d[g, 1]
        limit = limits[g] + 1e-6
        a, b, c = conics[g, 0], conics[g, 1], conics[g, 2]
        tx0, tx1, ty0, ty1 = _tile_range(u, v, radii[g], tiles_x, tiles_y)
        for ty in range(ty0, ty1):  # per row of tiles, the columns whose pixels [x0, x0 + 15] meet the span
            xl, xr = _band_span(u, v, a, b, c, limit, ty * TILE)
            if xl > xr:
                continue
            for tx in range(max(tx0, int(np.ceil((xl - (TILE - 1)) / TILE))), min(tx1, int(np.floor(xr / TILE)) + 1)):
                pair_tile[j] = ty * tiles_x + tx
                pair_gauss[j] = g
                j += 1
    # stable counting sort by tile (pairs stay in depth order within a tile), in ``parts`` parts (the threads): part
    # p counts its share of the slots per tile, and its pairs of a tile follow those of the parts before it
    n_slots = pair_tile.shape[0]
    fill = np.zeros((parts, n_tiles), np.int64)
    for part in prange(parts):
        for i in range(part * n_slots // parts, (part + 1) * n_slots // parts):
            if pair_tile[i] >= 0:
                fill[part, pair_tile[i]] += 1
    offsets = np.empty(n_tiles + 1, np.int64)
    total = 0
    for t in range(n_tiles):
        offsets[t] = total
        for part in range(parts):
            count = fill[part, t]
            fill[part, t] = total
            total += count
    offsets[n_tiles] = total
    pairs = np.empty(total, np.int32)
    for part in prange(parts):
        for i in range(part * n_slots // parts, (part + 1) * n_slots // parts):
            t = pair_tile[i]
            if t >= 0:
                pairs[fill[part, t]] = pair_gauss[i]
                fill[part, t] += 1
    return offsets, pairs


_TILE_COST = 4  # a tile's own work (its state set up, its pixels written out) in pairs' worth


@njit(cache=True)
def _tile_parts(offsets, parts):
    """(parts + 1,) tile bounds: ``parts`` runs of consecutive tiles (row-major), each with about the same work,
    counted as its pairs plus _TILE_COST per tile. Equal numbers of tiles would leave a thread idle under an
    empty sky (Gaussians in the lower part of the view only: 2 threads were 1.05x one)."""
    n_tiles = offsets.shape[0] - 1
    total = offsets[n_tiles] + _TILE_COST * n_tiles
    bounds = np.empty(parts + 1, np.int64)
    bounds[0], bounds[parts] = 0, n_tiles
    tile = 0
    for part in range(1, parts):
        share = total * part // parts
        while tile < n_tiles and offsets[tile] + _TILE_COST * tile < share:
            tile += 1
        # the bound nearest to the share: this tile's start, or the one before it
        if tile > bounds[part - 1] and share - offsets[tile - 1] - _TILE_COST * (tile - 1) < \
                offsets[tile] + _TILE_COST * tile - share:
            tile -= 1
        bounds[part] = tile
    return bounds


@njit(cache=True, inline="always")
def _tile_bounds(tile, tiles_x, width, height):
    """Pixel bounds of a tile: (x0, y0, x_end, y_end), the ends clipped to the image."""
    x0 = (tile % tiles_x) * TILE
    y0 = (tile // tiles_x) * TILE
    return x0, y0, min(x0 + TILE, width), min(y0 + TILE, height)


@njit(cache=True)
def _constants(like):
    """(0.5, ALPHA_MAX, ALPHA_MIN, T_MIN, 1, the pads of ``_block_span``) in the dtype of the array ``like``."""
    c = np.array([0.5, ALPHA_MAX, ALPHA_MIN, T_MIN, 1.0, 1e-2, 1e-3]).astype(like.dtype)
    return c[0], c[1], c[2], c[3], c[4], c[5], c[6]


@njit(cache=True, inline="always")
def _row_range(v, a, b, c, limit, y0, y_end):
    """Rows [ya, yb) of the tile that the ellipse d^T conic d <= limit reaches: |dy| <= sqrt(limit a / det)."""
    det = a * c - b * b
    reach = np.sqrt(limit * a / det) + 1e-3 if det > 0 else 1e9
    return max(y0, int(np.ceil(v - reach))), min(y_end, int(np.floor(v + reach)) + 1)


# a tile's per-pixel state lives in one buffer of planes of 256 pixels, so that LLVM sees one array at constant
# offsets (separate arrays each need run-time overlap checks against the others, at every step). A plane holds the
# tile as its two 8-pixel wide halves, each 16 rows of 8: so two rows of a half are 16 consecutive pixels, a
# block, the kernels' step (16 lanes, two AVX2 vectors). A Gaussian's ellipse covers on average ~40 % of a 16-pixel
# tile row; stepping over the halves that it reaches takes ~30 % fewer steps than stepping over whole rows.
_PLANE = TILE * TILE
_HW = TILE // 2  # a half's width
_BLOCK = 2 * _HW  # a block: two rows of a half, 16 pixels
_BLOCKS = TILE // 2  # blocks per half
_C0, _C1, _C2, _D, _STOP, _X, _Y = (np.uint64(j * _PLANE) for j in range(1, 8))  # plane 0: the transmittance
_FORWARD_PLANES = 8


@njit(cache=True, inline="always")
def _pixel(dx, dy):
    """Position in a tile's plane of the pixel (dx, dy) from the tile's corner (see _PLANE)."""
    return np.uint64((dx // _HW) * (TILE * _HW) + dy * _HW + dx % _HW)


@njit(cache=True, inline="always")
def _span_constants(a, b, c, limit, pad):
    """A pair's constants for ``_block_span``: (1 / a, b / a, a (limit + pad), det), det = a c - b^2 (where det <= 0,
    a degenerate conic, a_limit is huge: every block is reached)."""
    det = a * c - b * b
    return 1 / a, b / a, a * (limit + pad) if det > 0 else 1e30 * a, det


@njit(cache=True, inline="always")
def _block_span(u, dy, inv_a, b_a, a_limit, det, zero, one, pad_px):
    """Pixel x range [xl, xr] that contains the ellipse d^T conic d <= limit + pad (``_span_constants``) in the rows
    dy and dy + 1 from its center: its center line u - (b / a) dy at both rows, widened by the largest half width
    over the two, sqrt(a limit - det dy^2) / a, and by pad_px. The pads keep float32 rounding from leaving out a
    pixel that the alpha test draws."""
    dy_widest = min(max(zero, dy), dy + one)
    half_width = np.sqrt(max(a_limit - det * dy_widest * dy_widest, zero)) * inv_a + pad_px
    center = u - b_a * dy
    return min(center, center - b_a) - half_width, max(center, center - b_a) + half_width


@njit(cache=True, inline="always")
def _pair(g, means2d, conics, colors, opacities, depths, limits, y0, y_end, half, pad_q):
    """Gaussian ``g``'s attributes and its constants in a tile with rows y0 .. y_end - 1, as one flat tuple (numba's
    parallel analysis rejects nested ones here): u, v, a, b, c, opacity, r, g, b, depth, its rows ya, yb
    (``_row_range``), -a / 2, -c / 2 and the four ``_span_constants``."""
    u, v = means2d[g, 0], means2d[g, 1]
    a, b, c = conics[g, 0], conics[g, 1], conics[g, 2]
    limit = limits[g]
    ya, yb = _row_range(v, a, b, c, limit, y0, y_end)
    inv_a, b_a, a_limit, det = _span_constants(a, b, c, limit, pad_q)
    return (u, v, a, b, c, opacities[g], colors[g, 0], colors[g, 1], colors[g, 2], depths[g], ya, yb, -half * a,
            -half * c, inv_a, b_a, a_limit, det)


@njit(cache=True, inline="always")
def _block(dx, dy):
    """Index of the block (half h, block m at h * _BLOCKS + m) holding the pixel (dx, dy) from the tile's corner."""
    return (dx // _HW) * _BLOCKS + dy // 2


@njit(cache=True, inline="always")
def _init_coordinates(P, x0, y0, dtype):
    """Write each pixel's image coordinates into the planes _X and _Y of the tile buffer ``P``."""
    for dy in range(TILE):
        for dx in range(TILE):
            p = _pixel(dx, dy)
            P[_X + p] = dtype.type(x0 + dx)
            P[_Y + p] = dtype.type(y0 + dy)


@njit(cache=True, inline="always")
def _blend(F, p, k, power, o, cr, cg, cb, z, alpha_max, alpha_min, t_min, one, zero):
    """Blend pair ``k`` (its place in the tile's list, as a float) into pixel ``p`` of the forward's tile buffer ``F``
    -> 1 when the pixel saturates here (it stops before this Gaussian: k becomes its stop), else 0. ``one`` and
    ``zero`` are ``opaque``: every store is unconditional."""
    alpha = min(alpha_max, o * exp_neg(power))
    t = F[p]
    stop_at = F[_STOP + p]
    test_t = t * (one - alpha)
    hit = (k < stop_at) & (power <= zero) & (alpha >= alpha_min)
    stop = hit & (test_t < t_min)
    use = hit & (test_t >= t_min)
    alpha_used = alpha if use else zero
    w = alpha_used * t
    F[_C0 + p] += w * cr
    F[_C1 + p] += w * cg
    F[_C2 + p] += w * cb
    F[_D + p] += w * z
    F[p] = t * (one - alpha_used)
    F[_STOP + p] = stop_at - (stop_at - k) * (one if stop else zero)
    return one if stop else zero


@njit(parallel=True, cache=True, fastmath=True)
def rasterize_forward(means2d, conics, colors, opacities, depths, limits, offsets, pairs, width, height, background,
                      parts):
    """-> color (H, W, 3), depth (H, W), final transmittance (H, W), stop (H, W) int32: the pair before which the
    pixel saturated (the tile's end, ``offsets[tile + 1]``, where it did not). Only pairs before a pixel's stop
    reach it, and among them all that pass the alpha test. Each Gaussian visits the blocks (two rows of a tile
    half: 16 vectorized lanes, ``_blend`` per pixel, every test a select, no branch) that its alpha >= 1/255
    ellipse reaches, skipping those whose pixels have all saturated."""
    dtype = means2d.dtype
    tiles_x = (width + TILE - 1) // TILE
    n_tiles = offsets.shape[0] - 1
    out_color = np.empty((height, width, 3), dtype)
    out_depth = np.empty((height, width), dtype)
    out_t = np.empty((height, width), dtype)
    out_stop = np.empty((height, width), np.int32)
    # constants in the input's precision: float32 math stays float32
    half, alpha_max, alpha_min, t_min, one, pad_q, pad_px = _constants(means2d)
    zero = opaque(one - one)
    one = opaque(one)
    bounds = _tile_parts(offsets, parts)
    for part in prange(bounds.shape[0] - 1):  # a thread's run of tiles
        for tile in range(bounds[part], bounds[part + 1]):
            x0, y0, x_end, y_end = _tile_bounds(tile, tiles_x, width, height)
            # planes: transmittance, color, depth, stop (the pair count where not saturated; -1 outside the image: the
            # places of pairs in the tile's list, as floats, exact below 2^24), pixel x and y
            first, count = offsets[tile], offsets[tile + 1] - offsets[tile]
            F = np.zeros(_FORWARD_PLANES * _PLANE, dtype)
            F[:_PLANE] = one
            F[_STOP:_STOP + _PLANE] = -one
            _init_coordinates(F, x0, y0, dtype)
            block_live = np.zeros(2 * _BLOCKS, np.int64)  # live pixels per block (half h, block m at h * _BLOCKS + m)
            for y in range(y0, y_end):
                for x in range(x0, x_end):
                    F[_STOP + _pixel(x - x0, y - y0)] = dtype.type(count)
                    block_live[_block(x - x0, y - y0)] += 1
            remaining = (x_end - x0) * (y_end - y0)
            for k in range(first, first + count):
                if remaining == 0:
                    break
                g = pairs[k]
                kf = dtype.type(k - first)  # its place, a float as the stop plane (int64 lanes: twice the vectors)
                u, v, a, b, c, o, cr, cg, cb, z, ya, yb, ha, hc, inv_a, b_a, a_limit, det = _pair(
                    g, means2d, conics, colors, opacities, depths, limits, y0, y_end, half, pad_q)
                for m in range((ya - y0) // 2, (yb - 1 - y0) // 2 + 1):
                    xl, xr = _block_span(u, F[_Y + np.uint64(m * _BLOCK)] - v, inv_a, b_a, a_limit, det, zero, one,
                                         pad_px)
                    for h in range(2):
                        xh = x0 + h * _HW
                        if block_live[h * _BLOCKS + m] == 0 or xr < xh or xl > xh + _HW - 1:
                            continue
                        base = np.uint64(h * (TILE * _HW) + m * _BLOCK)
                        stopped = zero  # a float count: an int64 one would narrow the vectors
                        for i in range(_BLOCK):
                            p = base + np.uint64(i)  # unsigned: no negative-index wrap, so LLVM vectorizes
                            dx, dy = F[_X + p] - u, F[_Y + p] - v
                            stopped += _blend(F, p, kf, dx * (ha * dx - b * dy) + hc * dy * dy, o, cr, cg, cb, z,
                                              alpha_max, alpha_min, t_min, one, zero)
                        block_live[h * _BLOCKS + m] -= int(stopped)
                        remaining -= int(stopped)
            for y in range(y0, y_end):
                for x in range(x0, x_end):
                    p = _pixel(x - x0, y - y0)
                    t = F[p]
                    out_color[y, x, 0] = F[_C0 + p] + t * background[0]
                    out_color[y, x, 1] = F[_C1 + p] + t * background[1]
                    out_color[y, x, 2] = F[_C2 + p] + t * background[2]
                    out_depth[y, x] = F[_D + p]
                    out_t[y, x] = t
                    out_stop[y, x] = first + int(F[_STOP + p])
    return out_color, out_depth, out_t, out_stop


# the backward's planes (see rasterize_forward; _X and _Y as there)
_T, _BEHIND, _G0, _G1, _G2 = (np.uint64(j * _PLANE) for j in range(5))
_GD = np.uint64(8 * _PLANE)  # planes 5 to 7: the stop, x and y planes, as the forward's
_PLANES = 9
# the pair's sums per lane of a block, in their own array (summed once per pair: a horizontal sum per block costs
# more than the block), 16 lanes per half: the opacity's gradient sum(dalpha G), then sum(dpower dy) and
# sum(dpower dy^2), with dpower = dalpha o G (so sum(dpower) is o times the first; a lane's dx is the same in
# every block of its half: these give the mean's and conic's five gradients at the end), then the gradients of
# color and depth; last, each lane's pixel x
_LANE_SLOTS = 2 * _BLOCK
_DO, _P1, _P2, _DR, _DG, _DBL, _DZ, _XL = (np.uint64(j * _LANE_SLOTS) for j in range(8))
_ACC_ROWS = 8  # the seven sums and the lanes' x


@njit(cache=True, inline="always")
def _undo(B, p, k, power, o, cr, cg, cb, z, alpha_max, alpha_min, one, zero):
    """Undo pair ``k`` at pixel ``p`` of the backward's tile buffer ``B`` (back to front) -> its weight times the
    color and depth gradients (4), dalpha G, dalpha o G (dpower)."""
    G = exp_neg(power)
    raw = o * G
    alpha = min(alpha_max, raw)
    hit = (k < B[_STOP + p]) & (power <= zero) & (alpha >= alpha_min)
    inv = one / (one - alpha)
    t_after = B[_T + p]
    t_before = t_after * inv  # transmittance before this Gaussian
    w = alpha * t_before if hit else zero
    B[_T + p] = t_after * (inv if hit else one)  # one is opaque: an unconditional store (see ``opaque``)
    g0, g1, g2, gd = B[_G0 + p], B[_G1 + p], B[_G2 + p], B[_GD + p]
    # d(out)/d(alpha) = T c - (what is behind) / (1 - alpha); the silhouette's part, -T_final / (1 - alpha), is in
    # what is behind
    g_dot_c = g0 * cr + g1 * cg + g2 * cb + gd * z
    dalpha = t_before * g_dot_c - B[_BEHIND + p] * inv
    B[_BEHIND + p] += w * g_dot_c
    dalpha = dalpha if hit & (raw < alpha_max) else zero  # alpha clamped at 0.99: no gradient
    return g0 * w, g1 * w, g2 * w, gd * w, dalpha * G, dalpha * raw


@njit(parallel=True, cache=True, fastmath=True, error_model="numpy")
def rasterize_backward(means2d, conics, colors, opacities, depths, limits, offsets, pairs, width, height,
                       background, final_t, stop, grad_color, grad_depth, grad_silhouette, parts):
    """Gradient of each (tile, Gaussian) pair -> (P, 10): du, dv, da, db, dc, dcolor (3), dopacity, ddepth.
    Back to front over the blocks each Gaussian reached in the forward, 16 lanes a block as in the forward
    (``_undo`` per pixel), skipping those whose pixels all stopped in front of it."""
    return _backward(means2d, conics, colors, opacities, depths, limits, offsets, pairs, width, height, background,
                     final_t, stop, grad_color, grad_depth, grad_silhouette, parts, True)


@njit(parallel=True, cache=True, fastmath=True, error_model="numpy")
def rasterize_backward_without_colors(means2d, conics, colors, opacities, depths, limits, offsets, pairs, width,
                                      height, background, final_t, stop, grad_color, grad_depth, grad_silhouette,
                                      parts):
    """``rasterize_backward`` without the colors' gradients (their slots 0), for a render whose colors need none
    (pose-only tracking): 3 of the 7 lane sums fewer, the backward 1-15 % faster (blocks, AVX2)."""
    return _backward(means2d, conics, colors, opacities, depths, limits, offsets, pairs, width, height, background,
                     final_t, stop, grad_color, grad_depth, grad_silhouette, parts, False)


# numpy's error model: 1 / x without a branch. Inlined into the two entries above with color_grads a constant,
# so that each compiles its own loop without the branch (a run-time flag in the loop kept LLVM from vectorizing it)
@njit(cache=True, inline="always", fastmath=True, error_model="numpy")
def _backward(means2d, conics, colors, opacities, depths, limits, offsets, pairs, width, height, background,
              final_t, stop, grad_color, grad_depth, grad_silhouette, parts, color_grads):
    dtype = means2d.dtype
    tiles_x = (width + TILE - 1) // TILE
    n_tiles = offsets.shape[0] - 1
    out = np.empty((pairs.shape[0], PAIR_GRADS), dtype)  # each tile fills its rows (zeros behind its last pair)
    half, alpha_max, alpha_min, _, one, pad_q, pad_px = _constants(means2d)  # no T_MIN: stop has it
    zero = one - one
    one = opaque(one)
    bounds = _tile_parts(offsets, parts)
    for part in prange(bounds.shape[0] - 1):  # a thread's run of tiles
        for tile in range(bounds[part], bounds[part + 1]):
            x0, y0, x_end, y_end = _tile_bounds(tile, tiles_x, width, height)
            # planes: the transmittance behind the Gaussian being undone; what is behind it (color and depth accumulated
            # back to front, background included) dotted with the output gradient, less the silhouette's gradient times
            # the final transmittance (d silhouette / d alpha = T_final / (1 - alpha)); the color and depth gradients;
            # pixel x and y; stop (-1 outside the image: no pair reaches it)
            first = offsets[tile]
            B = np.zeros(_PLANES * _PLANE, dtype)
            B[_STOP:_STOP + _PLANE] = -one
            _init_coordinates(B, x0, y0, dtype)
            acc = np.zeros(_ACC_ROWS * _LANE_SLOTS, dtype)
            for q in range(_LANE_SLOTS):
                acc[_XL + np.uint64(q)] = dtype.type(x0 + (q // _BLOCK) * _HW + q % _HW)
            block_last = np.full(2 * _BLOCKS, -1, np.int64)  # the last pair before a block's stops: behind it, skipped
            tile_last = -1
            for y in range(y0, y_end):
                for x in range(x0, x_end):
                    p = _pixel(x - x0, y - y0)
                    t = final_t[y, x]
                    g0, g1, g2 = grad_color[y, x, 0], grad_color[y, x, 1], grad_color[y, x, 2]
                    B[_T + p] = t
                    B[_BEHIND + p] = t * (g0 * background[0] + g1 * background[1] + g2 * background[2]
                                          - grad_silhouette[y, x])
                    B[_G0 + p], B[_G1 + p], B[_G2 + p] = g0, g1, g2
                    B[_GD + p] = grad_depth[y, x]
                    B[_STOP + p] = dtype.type(stop[y, x] - first)
                    block = _block(x - x0, y - y0)
                    block_last[block] = max(block_last[block], stop[y, x] - 1)
                    tile_last = max(tile_last, stop[y, x] - 1)
            out[max(tile_last + 1, offsets[tile]):offsets[tile + 1]] = zero  # pairs behind every pixel's stop
            for k in range(tile_last, offsets[tile] - 1, -1):
                g = pairs[k]
                kf = dtype.type(k - first)  # compared with the stop plane
                u, v, a, b, c, o, cr, cg, cb, z, ya, yb, ha, hc, inv_a, b_a, a_limit, det = _pair(
                    g, means2d, conics, colors, opacities, depths, limits, y0, y_end, half, pad_q)
                touched = 0  # bit h: the pair reached half h
                for m in range((ya - y0) // 2, (yb - 1 - y0) // 2 + 1):
                    xl, xr = _block_span(u, B[_Y + np.uint64(m * _BLOCK)] - v, inv_a, b_a, a_limit, det, zero, one,
                                         pad_px)
                    for h in range(2):
                        xh = x0 + h * _HW
                        if k > block_last[h * _BLOCKS + m] or xr < xh or xl > xh + _HW - 1:
                            continue
                        touched |= 1 << h
                        base = np.uint64(h * (TILE * _HW) + m * _BLOCK)
                        slots = np.uint64(h * _BLOCK)
                        for i in range(_BLOCK):
                            p = base + np.uint64(i)  # unsigned: no negative-index wrap, so LLVM vectorizes
                            lane = slots + np.uint64(i)
                            dx, dy = B[_X + p] - u, B[_Y + p] - v
                            r0, r1, r2, rd, ro, rp = _undo(B, p, kf, dx * (ha * dx - b * dy) + hc * dy * dy, o, cr, cg,
                                                           cb, z, alpha_max, alpha_min, one, zero)
                            if color_grads:
                                acc[_DR + lane] += r0
                                acc[_DG + lane] += r1
                                acc[_DBL + lane] += r2
                            acc[_DZ + lane] += rd
                            acc[_DO + lane] += ro
                            acc[_P1 + lane] += rp * dy
                            acc[_P2 + lane] += rp * dy * dy
                # power = -0.5 (a dx^2 + c dy^2) - b dx dy, dx = px - u: d/du = dpower (a dx + b dy), d/dv = dpower
                # (b dx + c dy), d/da = -dpower dx^2 / 2, d/db = -dpower dx dy, d/dc = -dpower dy^2 / 2
                # the lane sums -> the pair's (a loop of 16 lanes per half touched: LLVM sums each in a vector, emptying
                # acc for the next)
                s_dx = s_dx2 = s_dy = s_dxdy = s_dy2 = s_r = s_g = s_b = s_o = s_z = zero
                for h in range(2):
                    if not touched & (1 << h):
                        continue
                    for i in range(_BLOCK):
                        lane = np.uint64(h * _BLOCK + i)
                        dx = acc[_XL + lane] - u
                        s_dx += acc[_DO + lane] * dx
                        s_dx2 += acc[_DO + lane] * dx * dx
                        s_dy += acc[_P1 + lane]
                        s_dxdy += acc[_P1 + lane] * dx
                        s_dy2 += acc[_P2 + lane]
                        s_r += acc[_DR + lane]
                        s_g += acc[_DG + lane]
                        s_b += acc[_DBL + lane]
                        s_o += acc[_DO + lane]
                        s_z += acc[_DZ + lane]
                        for q in (_DO, _P1, _P2, _DR, _DG, _DBL, _DZ):
                            acc[q + lane] = zero
                s_dx, s_dx2 = o * s_dx, o * s_dx2  # sum(dpower dx), sum(dpower dx^2)
                out[k, 0], out[k, 1] = a * s_dx + b * s_dy, b * s_dx + c * s_dy
                out[k, 2], out[k, 3], out[k, 4] = -half * s_dx2, -s_dxdy, -half * s_dy2
                out[k, 5], out[k, 6], out[k, 7], out[k, 8], out[k, 9] = s_r, s_g, s_b, s_o, s_z  # color, opacity, depth
    return out


@njit(parallel=True, cache=True)
def reduce_pairs(pair_grads, pairs, n_gaussians, parts):
    """Sum the pair slots per Gaussian -> the gradients of means2d (N, 2), conics (N, 3), colors (N, 3), opacities
    (N,) and depths (N,), each contiguous. Each of ``parts`` (the threads) owns a range of Gaussians (no write races)
    and reads every pair's Gaussian index, adding only its own."""
    dtype = pair_grads.dtype
    g_means2d = np.zeros((n_gaussians, 2), dtype)
    g_conics = np.zeros((n_gaussians, 3), dtype)
    g_colors = np.zeros((n_gaussians, 3), dtype)
    g_opacities = np.zeros(n_gaussians, dtype)
    g_depths = np.zeros(n_gaussians, dtype)
    for part in prange(parts):
        lo, hi = part * n_gaussians // parts, (part + 1) * n_gaussians // parts
        for k in range(pairs.shape[0]):
            g = pairs[k]
            if lo <= g < hi:
                for j in range(2):
                    g_means2d[g, j] += pair_grads[k, j]
                for j in range(3):
                    g_conics[g, j] += pair_grads[k, 2 + j]
                    g_colors[g, j] += pair_grads[k, 5 + j]
                g_opacities[g] += pair_grads[k, 8]
                g_depths[g] += pair_grads[k, 9]
    return g_means2d, g_conics, g_colors, g_opacities, g_depths


def set_threads(threads: int) -> None:
    """Threads numba's prange uses (at most the cores numba found)."""
    numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
