import numpy as np
import pytest

from offboard.evaluation.image_metrics import psnr, ssim


def test_psnr_of_a_known_difference_and_mask():
    gt = np.full((20, 30, 3), 0.5)
    pred = gt + 0.1
    assert psnr(pred, gt) == pytest.approx(20.0)
    pred[:10] = 0.0  # a ruined top half, masked out
    mask = np.zeros((20, 30), bool)
    mask[10:] = True
    assert psnr(pred, gt, mask) == pytest.approx(20.0)
    assert psnr(pred, gt) < 10.0
    assert psnr(gt, gt) == float("inf")


def test_psnr_on_uint8():
    gt = np.full((8, 8), 100, np.uint8)
    assert psnr(gt + np.uint8(10), gt) == pytest.approx(10 * np.log10(255 ** 2 / 100))


def test_ssim_identical_noisy_and_masked():
    rng = np.random.default_rng(0)
    img = rng.uniform(0, 1, (64, 64, 3))
    assert ssim(img, img) == pytest.approx(1.0)
    noisy = np.clip(img + rng.normal(0, 0.2, img.shape), 0, 1)
    assert ssim(noisy, img) < 0.9
    half = img.copy()
    half[:, 32:] = noisy[:, 32:]
    mask = np.zeros((64, 64), bool)
    mask[:, :20] = True
    assert ssim(half, img, mask) == pytest.approx(1.0, abs=1e-6)


def test_bad_inputs():
    with pytest.raises(ValueError, match="shapes differ"):
        psnr(np.zeros((4, 4)), np.zeros((4, 5)))
    with pytest.raises(ValueError, match="empty mask"):
        ssim(np.zeros((16, 16)), np.zeros((16, 16)), np.zeros((16, 16), bool))
