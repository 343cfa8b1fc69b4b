"""Photographic textures with mip-map pyramids, packed into one flat atlas for the ray caster.

The photographs are scikit-image's bundled sample images, all freely licensed (CC0 or public
domain, see their docstrings in ``skimage.data``): brick, grass, gravel (CC0 Textures), coffee,
chelsea, camera (CC0), astronaut, rocket, hubble_deep_field (public domain).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

PHOTOS = ("brick", "grass", "gravel", "coffee", "chelsea", "camera", "astronaut", "rocket", "hubble_deep_field")
MAX_LEVELS = 12


@dataclass(frozen=True)
class TextureAtlas:
    """All textures, linear RGB in [0, 1].

    data: flat float32 array of every level of every texture (row-major HxWx3 each).
    info: int64 (n_textures, MAX_LEVELS, 3) = (offset into data, width, height); levels past a
    texture's last one repeat the last (1x1 or so) level.
    names: texture names, index = texture id.
    """

    data: np.ndarray
    info: np.ndarray
    names: tuple[str, ...]

    def id(self, name: str) -> int:
        return self.names.index(name)


def _photo(name: str) -> np.ndarray:
    import skimage.data  # imported here: a tools-only dependency

    img = getattr(skimage.data, name)()
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    return img[:, :, :3]


def load_atlas(names: tuple[str, ...] = PHOTOS, size: int = 512) -> TextureAtlas:
    """Load photographs, crop to square, resize to ``size`` (a power of two), build mip levels."""
    chunks, info, offset = [], np.zeros((len(names), MAX_LEVELS, 3), np.int64), 0
    for i, name in enumerate(names):
        img = _photo(name)
        h, w = img.shape[:2]
        s = min(h, w)
        img = img[(h - s) // 2:(h - s) // 2 + s, (w - s) // 2:(w - s) // 2 + s]
        level = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
        for lv in range(MAX_LEVELS):
            hh, ww = level.shape[:2]
            info[i, lv] = (offset, ww, hh)
            chunks.append(level.ravel())
            offset += level.size
            if ww == 1:
                info[i, lv + 1:] = info[i, lv]
                break
            level = cv2.resize(level, (ww // 2, hh // 2), interpolation=cv2.INTER_AREA).reshape(hh // 2, ww // 2, 3)
    return TextureAtlas(np.concatenate(chunks).astype(np.float32), info, tuple(names))
