"""Camera effects applied to rendered linear RGB: exposure gain, optics blur, noise, quantization."""
from __future__ import annotations

import cv2
import numpy as np

from onboard.config import SensorEffectsConfig


def exposure_gain(index: int, amplitude: float, seed: int) -> float:
    """Smooth, seeded gain drift around 1 (same for both cameras of the pair)."""
    if amplitude == 0:
        return 1.0
    phases = np.random.default_rng([seed, 7]).uniform(0, 2 * np.pi, 3)
    periods = (97.0, 41.0, 17.0)
    wobble = sum(np.sin(2 * np.pi * index / p + ph) for p, ph in zip(periods, phases)) / 3.0
    return float(1.0 + amplitude * wobble)


def to_camera_image(rgb: np.ndarray, channels: int, gain: float, effects: SensorEffectsConfig,
                    rng: np.random.Generator) -> np.ndarray:
    """Linear RGB float32 (H, W, 3) in [0, 1] -> uint8 HxW (channels 1) or HxWx3 (channels 3).

    A slight Gaussian blur (sigma 0.5 px) stands for the lens's point-spread function and removes
    the ray caster's jagged edges; noise is added after it, as a sensor would.
    """
    img = cv2.GaussianBlur(rgb, (0, 0), 0.5) * (255.0 * gain)
    if channels == 1:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    if effects.noise_sigma > 0:
        img = img + rng.normal(0.0, effects.noise_sigma, img.shape).astype(np.float32)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)
