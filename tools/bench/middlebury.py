"""Stereo accuracy on real data with ground truth: scikit-image's Middlebury motorcycle pair."""
from __future__ import annotations

import numpy as np


def load_motorcycle() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(left, right uint8 HxWx3 RGB, ground-truth disparity float32 HxW, NaN where unknown)."""
    import skimage.data

    left, right, disp = skimage.data.stereo_motorcycle()
    return left, right, np.where(np.isfinite(disp), disp, np.nan).astype(np.float32)


def fill_from_left(disp: np.ndarray) -> np.ndarray:
    """Invalid (<= 0) disparities take the last valid value to their left on the row (0 if none):
    the usual way to score a sparse method on every ground-truth pixel."""
    valid = disp > 0
    idx = np.where(valid, np.arange(disp.shape[1])[None, :], 0)
    np.maximum.accumulate(idx, axis=1, out=idx)
    out = np.take_along_axis(disp, idx, axis=1)
    out[~np.maximum.accumulate(valid, axis=1)] = 0.0
    return out


def stereo_errors(disp: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """EPE (px) and bad-2px (fraction > 2 px) over every pixel with ground truth, invalid
    estimates filled from the left; plus density and the same figures on the valid pixels only."""
    known = np.isfinite(gt)
    valid = disp > 0
    err_all = np.abs(fill_from_left(disp) - gt)[known]
    err_valid = np.abs(disp - gt)[known & valid]
    return {"epe": float(err_all.mean()), "bad2": float((err_all > 2).mean()),
            "density": float(valid[known].mean()), "epe_valid": float(err_valid.mean()),
            "bad2_valid": float((err_valid > 2).mean())}
