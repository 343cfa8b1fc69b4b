"""The render's depth order: the parallel radix argsort against numpy's stable sort."""
import numpy as np
import pytest

from onboard.splat.cpu_sort import argsort_float32, depth_order


@pytest.mark.parametrize("parts", [1, 2, 3])
def test_radix_argsort_is_numpys_stable_argsort_on_every_kind_of_float32(parts):
    rng = np.random.default_rng(0)
    cases = [
        rng.uniform(2, 12, 20_000),  # depths of a map in view
        rng.uniform(-10, 10, 5000),  # behind the camera too
        rng.integers(-50, 50, 5000),  # runs of ~50 equal values
        [0.0, -0.0, 1.0, -1.0, -0.0, 0.0, 3e38, -3e38, 1e-45, -1e-45, np.inf, -np.inf],  # signed zeros, extremes
        [],
        [7.0],
    ]
    for values in cases:
        x = np.asarray(values, np.float32)
        expected = np.argsort(x + np.float32(0.0), kind="stable")  # + 0.0: -0.0 becomes 0.0, equal in the sort
        np.testing.assert_array_equal(argsort_float32(x, parts), expected)


def test_depth_order_is_nearest_first_with_ties_in_index_order_in_both_precisions():
    tied = np.array([3.0, 1.0, 3.0, 2.0, 1.0, 3.0])  # clones of a Gaussian share its depth
    for dtype in (np.float32, np.float64):
        order = depth_order(tied.astype(dtype))
        assert order.dtype == np.int64 and order.tolist() == [1, 4, 3, 0, 2, 5]
