"""Small closed submaps and flight folders for the store, upload and receive tests."""
from __future__ import annotations

import numpy as np

from onboard.config import load_config
from onboard.geometry.se3 import make_pose
from onboard.splat import GaussianMap
from onboard.submap.format import Submap, encode_image
from onboard.submap.keyframes import KeyframeDatabase, KeyframeEntry

from .conftest import REPO


def flight_config(*overrides):
    return load_config(REPO / "configs" / "sim_indoor.yaml", list(overrides))


def make_submap(submap_id: int, keyframes: int = 3, gaussians: int = 200, first_keyframe: int = 0,
                image_size=(64, 48), seed: int = 0) -> Submap:
    """A submap of random Gaussians made by ``keyframes`` keyframes (ids from ``first_keyframe``), with images."""
    rng = np.random.default_rng(seed + 100 * submap_id)
    ids = np.arange(first_keyframe, first_keyframe + keyframes)
    entries = []
    for k, kid in enumerate(ids):
        n = int(rng.integers(5, 30))
        T = make_pose(np.eye(3), np.array([0.5 * kid, 0.0, 0.0]))
        entries.append(KeyframeEntry(int(kid), int(kid) * 50_000_000, T, T, make_pose(np.eye(3), [0.5, 0, 0]),
                                     0.8, bool(k % 2), rng.uniform(0, 60, (n, 2)).astype(np.float32),
                                     rng.normal(size=(n, 128)).astype(np.float16),
                                     rng.uniform(1, 5, (n, 3)).astype(np.float32)))
    g = GaussianMap.create(rng.normal(size=(gaussians, 3)), rng.uniform(0.01, 0.1, gaussians),
                           rng.uniform(0, 1, (gaussians, 3)), rng.uniform(0.1, 0.9, gaussians),
                           keyframe_ids=rng.choice(ids, gaussians), isotropic=True)
    w, h = image_size
    images = {int(kid): encode_image(rng.integers(0, 255, (h, w, 3), dtype=np.uint8)) for kid in ids}
    return Submap(submap_id, g, KeyframeDatabase.from_entries(entries), images, length_m=0.5 * (keyframes - 1))
