"""The CPU kernel's own helpers: the exponential of its vectorised rows."""
import numba
import numpy as np

from onboard.splat.cpu_kernel import exp_neg


@numba.njit(fastmath=True)
def _exp_neg_all(x):
    out = np.empty_like(x)
    for i in range(x.shape[0]):
        out[i] = exp_neg(x[i])
    return out


def test_float32_exponential_is_within_1e_6_where_alpha_can_reach_1_over_255_and_float64_is_numpy_s():
    x = np.linspace(np.log(1 / 255), 0, 200_001)
    relative = np.abs(_exp_neg_all(x.astype(np.float32)) / np.exp(x) - 1)
    assert relative.max() < 1e-6
    # below ln(1/255) it is clamped at e^-6: still under 1/255, so such a Gaussian is not drawn at any opacity
    assert np.all(_exp_neg_all(np.array([-6.0, -50.0, -1e30], np.float32)) < 1 / 255)
    np.testing.assert_allclose(_exp_neg_all(x), np.exp(x), rtol=1e-15)  # float64: the exact exponential
