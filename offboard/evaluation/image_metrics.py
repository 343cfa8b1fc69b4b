"""Map rendering quality: PSNR and SSIM restricted to a mask (the paper masks by silhouette and
valid depth). LPIPS needs network weights (AlexNet/VGG) that cannot be obtained on this project's
machines; :data:`LPIPS_UNAVAILABLE` is what reports say instead of a number."""
from __future__ import annotations

import numpy as np
from skimage.metrics import structural_similarity

LPIPS_UNAVAILABLE = "LPIPS not computed: its backbone weights (AlexNet/VGG) are not available offline here"


def _as_float(img: np.ndarray) -> np.ndarray:
    img = np.asarray(img)
    return img.astype(np.float64) / 255.0 if img.dtype == np.uint8 else img.astype(np.float64)


def _check(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    if pred.shape != gt.shape:
        raise ValueError(f"image shapes differ: {pred.shape} vs {gt.shape}")
    m = np.ones(gt.shape[:2], bool) if mask is None else np.asarray(mask, bool)
    if m.shape != gt.shape[:2]:
        raise ValueError(f"mask shape {m.shape} does not match image {gt.shape[:2]}")
    if not m.any():
        raise ValueError("empty mask: no pixel to evaluate")
    return m


def psnr(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> float:
    """PSNR (dB) over masked pixels; images uint8 or float in [0, 1], HxW or HxWx3; mask HxW bool."""
    m = _check(pred, gt, mask)
    diff = (_as_float(pred) - _as_float(gt))[m]
    mse = float(np.mean(diff ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(1.0 / mse)


def ssim(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean SSIM (Gaussian window, as in 3DGS evaluations) over masked pixels."""
    m = _check(pred, gt, mask)
    p, g = _as_float(pred), _as_float(gt)
    _, smap = structural_similarity(p, g, data_range=1.0, gaussian_weights=True, sigma=1.5,
                                    use_sample_covariance=False, full=True,
                                    channel_axis=2 if p.ndim == 3 else None)
    if smap.ndim == 3:
        smap = smap.mean(axis=2)
    return float(smap[m].mean())
