"""A tiny scene for the refinement seeding tests: a 64x48 camera at the origin and a wall of gray spheres 2 m ahead
covering the right half of its view, so that the left half is what the map leaves uncovered."""
import numpy as np

from onboard.geometry.camera import PinholeIntrinsics
from onboard.splat.gaussians import GaussianMap

CAMERA = PinholeIntrinsics(40.0, 40.0, 31.5, 23.5, 64, 48)


def wall_on_the_right() -> GaussianMap:
    """Gray spheres 2 m ahead covering the right half of the view from the origin (x >= 0)."""
    ys, xs = np.mgrid[-1.5:1.5:31j, 0.05:1.8:18j]
    means = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, 2.0)], 1)
    return GaussianMap.create(means, np.full(len(means), 0.06), np.full((len(means), 3), 0.5),
                              np.full(len(means), 0.99), isotropic=True)
