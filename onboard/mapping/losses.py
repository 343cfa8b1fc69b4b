"""Photometric losses of the mapping and tracking optimisations (torch, differentiable).

SSIM runs in numba with its analytic backward: on this project's 2-core CPUs torch's separable Gaussian blur of the
five local moments costs ~30 ms forward + backward at 320x240, several renders' worth; the kernels here ~3 ms.
"""

from __future__ import annotations

import numba
import numpy as np
import torch

SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
_C1, _C2 = 0.01 ** 2, 0.03 ** 2


def _gaussian_kernel() -> np.ndarray:
    x = np.arange(SSIM_WINDOW) - SSIM_WINDOW // 2
    g = np.exp(-x ** 2 / (2 * SSIM_SIGMA ** 2))
    return (g / g.sum()).astype(np.float32)


_KERNEL = _gaussian_kernel()


@numba.njit(parallel=True, cache=True, fastmath=True)
def _blur(channels: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Separable filter ``g`` (odd, symmetric) over the last two axes of (K, H, W), zero padding. Symmetric and
    zero-padded, it is its own adjoint (the backward reuses it)."""
    k, h, w = channels.shape
    r = len(g) // 2
    rows = np.zeros_like(channels)
    out = np.zeros_like(channels)
    for c in numba.prange(k * h):
        src, dst = channels[c // h, c % h], rows[c // h, c % h]
        for t in range(-r, r + 1):
            lo, hi = max(0, -t), min(w, w - t)
            dst[lo:hi] += g[t + r] * src[lo + t:hi + t]
    for c in numba.prange(k * h):
        ch, y = c // h, c % h
        dst = out[ch, y]
        for t in range(max(-r, -y), min(r, h - 1 - y) + 1):
            dst += g[t + r] * rows[ch, y + t]
    return out


@numba.njit(parallel=True, cache=True, fastmath=True)
def _ssim_map(mu_x, mu_y, xx, yy, xy, c1, c2):
    """Per-pixel SSIM and its partials w.r.t. the blurred moments mu_x, E[x^2], E[xy] (all (C, H, W))."""
    s = np.empty_like(mu_x)
    d_mu = np.empty_like(mu_x)
    d_xx = np.empty_like(mu_x)
    d_xy = np.empty_like(mu_x)
    k, h, w = mu_x.shape
    for row in numba.prange(k * h):
        c, y = row // h, row % h
        for x in range(w):
            mx, my = mu_x[c, y, x], mu_y[c, y, x]
            a1 = 2 * mx * my + c1
            a2 = 2 * (xy[c, y, x] - mx * my) + c2
            b1 = mx * mx + my * my + c1
            b2 = (xx[c, y, x] - mx * mx) + (yy[c, y, x] - my * my) + c2
            v = a1 * a2 / (b1 * b2)
            s[c, y, x] = v
            d_mu[c, y, x] = v * (2 * my / a1 - 2 * my / a2 - 2 * mx / b1 + 2 * mx / b2)
            d_xx[c, y, x] = -v / b2
            d_xy[c, y, x] = 2 * v / a2
    return s, d_mu, d_xx, d_xy


class _SSIM(torch.autograd.Function):
    @staticmethod
    def forward(ctx, image, target):
        x = image.detach().permute(2, 0, 1).contiguous().numpy().astype(np.float32, copy=False)
        y = target.detach().permute(2, 0, 1).contiguous().numpy().astype(np.float32, copy=False)
        c = x.shape[0]
        moments = _blur(np.concatenate([x, y, x * x, y * y, x * y]), _KERNEL)
        s, d_mu, d_xx, d_xy = _ssim_map(*(moments[i * c:(i + 1) * c] for i in range(5)), np.float32(_C1),
                                        np.float32(_C2))
        ctx.saved = (x, y, d_mu, d_xx, d_xy)
        ctx.dtype = image.dtype
        return torch.tensor(float(s.mean(dtype=np.float64)), dtype=image.dtype)

    @staticmethod
    def backward(ctx, grad):
        x, y, d_mu, d_xx, d_xy = ctx.saved
        c = x.shape[0]
        back = _blur(np.concatenate([d_mu, d_xx, d_xy]), _KERNEL)
        g = (back[:c] + 2 * x * back[c:2 * c] + y * back[2 * c:]) * (float(grad) / x.size)
        return torch.from_numpy(g).permute(1, 2, 0).to(ctx.dtype), None


def ssim(image: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean SSIM of two (H, W, C) images in [0, 1] (11x11 Gaussian window, sigma 1.5, as 3DGS trains with; zero
    padding); differentiable w.r.t. ``image``."""
    if image.shape != target.shape or image.ndim != 3:
        raise ValueError(f"ssim needs two (H, W, C) images of one shape, got {tuple(image.shape)} and "
                         f"{tuple(target.shape)}")
    return _SSIM.apply(image, target)


def masked_l1(prediction: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean absolute difference over the pixels where ``mask`` (H, W) is true (all channels); 0 for an empty mask.
    prediction, target: (H, W) or (H, W, C)."""
    if not bool(mask.any()):
        return prediction.sum() * 0.0
    return (prediction - target).abs()[mask].mean()
