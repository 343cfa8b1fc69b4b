"""The CPU kernel's own helpers: the exponential of its vectorised rows and the binning of Gaussians into tiles."""
import numba
import numpy as np
import pytest

from onboard.splat.cpu_kernel import (TILE, _TILE_COST, _tile_parts, alpha_limits, bin_gaussians, exp_neg, opaque,
                                      rasterize_backward, rasterize_forward)


@numba.njit(fastmath=True)
def _exp_neg_all(x):
    out = np.empty_like(x)
    for i in range(x.shape[0]):
        out[i] = exp_neg(x[i])
    return out


def test_float32_exponential_is_within_7e_7_where_alpha_can_reach_1_over_255_and_float64_is_numpy_s():
    x = np.linspace(np.log(1 / 255), 0, 200_001)
    relative = np.abs(_exp_neg_all(x.astype(np.float32)) / np.exp(x) - 1)
    assert relative.max() < 7e-7
    # below ln(1/255) it is clamped at e^-6: still under 1/255, so such a Gaussian is not drawn at any opacity
    assert np.all(_exp_neg_all(np.array([-6.0, -50.0, -1e30], np.float32)) < 1 / 255)
    np.testing.assert_allclose(_exp_neg_all(x), np.exp(x), rtol=1e-15)  # float64: the exact exponential


@numba.njit
def _opaque_sum(x):
    return opaque(x) + opaque(x - x)  # x - x folds to 0 for LLVM, not the opaque one


def test_opaque_passes_its_value_through_unchanged_in_both_precisions():
    for value in (np.float32(0.1), np.float32(-3e-39), np.float64(1 / 3), np.float64(-1e300)):
        assert _opaque_sum(value) == value  # bit for bit: a float32 comes back as its exact float32 value


def _random_screen_gaussians(n, width, height, seed):
    """Screen-space Gaussians as the projection makes them: positions over and beyond the image, random
    anisotropic conics (sigmas 0.5-12 px, any orientation), opacities over (0, 1), radii from the extent."""
    rng = np.random.default_rng(seed)
    means2d = np.stack([rng.uniform(-20, width + 20, n), rng.uniform(-20, height + 20, n)], 1)
    sig = rng.uniform(0.5, 12.0, (n, 2))
    th = rng.uniform(0, np.pi, n)
    cos, sin = np.cos(th), np.sin(th)
    cov = np.empty((n, 2, 2))
    cov[:, 0, 0] = cos ** 2 * sig[:, 0] ** 2 + sin ** 2 * sig[:, 1] ** 2
    cov[:, 1, 1] = sin ** 2 * sig[:, 0] ** 2 + cos ** 2 * sig[:, 1] ** 2
    cov[:, 0, 1] = cov[:, 1, 0] = cos * sin * (sig[:, 0] ** 2 - sig[:, 1] ** 2)
    inv = np.linalg.inv(cov)
    conics = np.stack([inv[:, 0, 0], inv[:, 0, 1], inv[:, 1, 1]], 1)
    opacities = rng.uniform(0.002, 0.99, n)  # some under 1/255: never drawn
    extent = np.sqrt(2 * np.log(np.maximum(255 * opacities, 1.0)))
    radii = np.ceil(extent * np.sqrt(np.linalg.eigvalsh(cov)[:, 1])).astype(np.int32)
    depths = rng.uniform(1, 10, n)
    return means2d, conics, opacities, radii, depths


def test_binning_lists_exactly_the_tiles_the_alpha_ellipse_enters_in_depth_order():
    """Every (tile, Gaussian) pair with a pixel where alpha >= 1/255 is listed (else the render would lose it), no
    listed tile's pixel rectangle misses the ellipse (the culling is tight: a fine grid over the rectangle comes
    within 1e-3 of the limit), each list runs in depth order, and the parallel sort equals the one-part sort."""
    width, height, n = 70, 53, 300  # partial tiles at the right and bottom
    means2d, conics, opacities, radii, depths = _random_screen_gaussians(n, width, height, seed=3)
    order = np.argsort(depths, kind="stable")
    limits = alpha_limits(opacities)
    offsets, pairs = bin_gaussians(means2d, conics, limits, radii, order, width, height, 2)
    offsets1, pairs1 = bin_gaussians(means2d, conics, limits, radii, order, width, height, 1)
    np.testing.assert_array_equal(offsets, offsets1)
    np.testing.assert_array_equal(pairs, pairs1)
    tiles_x = (width + TILE - 1) // TILE
    rank = np.argsort(order)
    listed = set()
    for tile in range(offsets.shape[0] - 1):
        members = pairs[offsets[tile]:offsets[tile + 1]]
        assert np.all(np.diff(rank[members]) > 0)
        listed.update((tile, int(g)) for g in members)
    fine = np.linspace(0, TILE - 1, 121)
    expected = set()
    for g in range(n):
        limit = 2 * np.log(255 * opacities[g]) if 255 * opacities[g] > 1 else -1.0
        a, b, c = conics[g]
        for tile in range(offsets.shape[0] - 1):
            x0, y0 = (tile % tiles_x) * TILE, (tile // tiles_x) * TILE
            px, py = x0 + np.arange(TILE)[None, :], y0 + np.arange(TILE)[:, None]
            dx, dy = px - means2d[g, 0], py - means2d[g, 1]
            inside = (px < width) & (py < height)  # pixels of the image
            if np.any(((a * dx * dx + 2 * b * dx * dy + c * dy * dy) <= limit) & inside):
                expected.add((tile, g))
            if (tile, g) in listed:
                fx = x0 + fine[None, :] - means2d[g, 0]
                fy = y0 + fine[:, None] - means2d[g, 1]
                assert (a * fx * fx + 2 * b * fx * fy + c * fy * fy).min() <= limit + 1e-3, (tile, g)
    assert len(expected) > 200
    assert expected <= listed


def test_tile_parts_give_the_threads_equal_work_under_an_empty_sky():
    """All pairs in the last 10 of 100 tiles (Gaussians in the lower part of the view only): each part gets its
    share of the work (pairs plus a fixed cost per tile) to within one tile, not its share of the tiles."""
    counts = np.zeros(100, np.int64)
    counts[90:] = 1000
    offsets = np.concatenate([[0], np.cumsum(counts)])
    for parts in (1, 2, 3):
        bounds = _tile_parts(offsets, parts)
        assert bounds[0] == 0 and bounds[-1] == 100 and np.all(np.diff(bounds) >= 0)
        work = np.array([offsets[b] - offsets[a] + _TILE_COST * (b - a) for a, b in zip(bounds[:-1], bounds[1:])])
        assert np.all(np.abs(work - work.sum() / parts) <= 1000 + _TILE_COST), (parts, work)
    assert _tile_parts(np.zeros(5, np.int64), 2).tolist() == [0, 2, 4]  # no pairs: the tiles alone


@pytest.mark.parametrize("parts", [1, 2, 3, 7])
def test_kernels_give_the_same_images_and_gradients_whatever_the_split_of_tiles_among_threads(parts):
    width, height, n = 70, 53, 300
    means2d, conics, opacities, radii, depths = _random_screen_gaussians(n, width, height, seed=4)
    limits = alpha_limits(opacities)
    offsets, pairs = bin_gaussians(means2d, conics, limits, radii, np.argsort(depths, kind="stable"), width, height, 2)
    colors = np.random.default_rng(5).random((n, 3))
    rng = np.random.default_rng(6)
    grads = rng.random((height, width, 3)), rng.random((height, width)), rng.random((height, width))
    background = np.array([0.1, 0.2, 0.3])
    args = (means2d, conics, colors, opacities, depths, limits, offsets, pairs, width, height, background)
    one = rasterize_forward(*args, 1)
    split = rasterize_forward(*args, parts)
    for a, b in zip(one, split):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(rasterize_backward(*args, one[2], one[3], *grads, 1),
                                  rasterize_backward(*args, split[2], split[3], *grads, parts))
