"""offboard/refine/structure.py: spheres become ellipsoids without changing the image, refinement raises the held-out
PSNR of a small simulated submap, the scale regularisation shrinks the smallest axis, and the path cap keeps every
Gaussian smaller than its distance from the flown path allows."""
import numpy as np
import pytest
import torch

from offboard.evaluation.image_metrics import psnr
from offboard.refine.structure import (cap_scales, distance_to_path, refine_gaussians, resize_rgb, to_ellipsoids,
                                      training_views)
from onboard.splat.gaussians import GaussianMap
from onboard.config import RefineConfig
from onboard.splat.render import render

from .refine_submap import build_submap

HELD_OUT_GAIN_DB = 4.0  # the target on flights; measured +13 dB on this small noiseless scene (300 steps)


@pytest.fixture(scope="module")
def small():
    return build_submap()


def _held_out_psnr(gaussians, small) -> float:
    cam = small["cfg"].rig.calibration.intrinsics
    values = []
    for image, T in small["held_out"]:
        with torch.no_grad():
            out = render(gaussians, cam, T)
        mask = out.silhouette.numpy() > 0.5
        values.append(psnr(out.color.clamp(0, 1).numpy(), resize_rgb(image, cam).numpy(), mask))
    return float(np.mean(values))


def test_spheres_become_ellipsoids_that_render_the_same(small):
    spheres = small["submap"].gaussians
    ellipsoids = to_ellipsoids(spheres)
    assert spheres.isotropic and not ellipsoids.isotropic and len(ellipsoids) == len(spheres)
    np.testing.assert_allclose(ellipsoids.scales.detach(), spheres.scales.detach())
    cam = small["cfg"].rig.calibration.intrinsics
    T = small["submap"].keyframes.T_world_cam[1]
    with torch.no_grad():
        a, b = render(spheres, cam, T), render(ellipsoids, cam, T)
    np.testing.assert_allclose(a.color.numpy(), b.color.numpy(), atol=1e-5)
    np.testing.assert_allclose(a.depth.numpy(), b.depth.numpy(), atol=1e-4)


def test_refinement_raises_the_held_out_psnr(small):
    cfg = RefineConfig(iterations=300)
    views = training_views(small["submap"], small["cfg"].rig.calibration.intrinsics, cfg.render_scale)
    assert len(views) == 7
    refined, stats = refine_gaussians(small["submap"].gaussians, views, cfg, seed=0)
    before, after = _held_out_psnr(small["submap"].gaussians, small), _held_out_psnr(refined, small)
    assert after > before + HELD_OUT_GAIN_DB, (before, after)
    assert stats.loss_last < stats.loss_first and stats.iterations == 300 and stats.views == 7
    again, _ = refine_gaussians(small["submap"].gaussians, views, cfg, seed=0)  # deterministic for a seed
    np.testing.assert_array_equal(again.means.detach().numpy(), refined.means.detach().numpy())


def test_the_scale_regularisation_shrinks_the_smallest_axis(small):
    views = training_views(small["submap"], small["cfg"].rig.calibration.intrinsics, 1.0)
    smallest = {}
    for weight in (0.0, 1.0):
        cfg = RefineConfig(iterations=150, scale_warmup=20, scale_weight=weight, prune_every=0)
        refined, _ = refine_gaussians(small["submap"].gaussians, views, cfg, seed=0)
        smallest[weight] = float(refined.scales.detach().min(dim=1).values.median())
    assert smallest[1.0] < 0.8 * smallest[0.0], smallest


def test_spheres_stay_spheres_when_asked_and_an_empty_view_list_is_refused(small):
    refined, _ = refine_gaussians(small["submap"].gaussians, training_views(small["submap"], small["cfg"].rig.calibration
                                                                            .intrinsics, 1.0),
                                  RefineConfig(iterations=5, anisotropic=False), seed=0)
    assert refined.isotropic
    with pytest.raises(ValueError, match="at least one keyframe image"):
        refine_gaussians(small["submap"].gaussians, [], RefineConfig(iterations=5))


def test_distance_to_the_path_is_to_its_nearest_segment():
    path = torch.tensor([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [4.0, 4.0, 0.0]], dtype=torch.float64)
    points = torch.tensor([[2.0, 1.5, 0.0],    # beside the first segment
                           [5.0, 2.0, 0.0],    # beside the second
                           [-3.0, 0.0, 4.0],   # beyond the first vertex: to it
                           [2.0, 0.0, 0.0]], dtype=torch.float64)  # on the path
    # to a micrometer: the on-path point's squared distance is a sum of products (~1e-8 m left)
    np.testing.assert_allclose(distance_to_path(points, path).numpy(), [1.5, 1.0, 5.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(distance_to_path(points, path[:1]).numpy(), [2.5, np.hypot(5, 2), 5.0, 2.0], atol=1e-12)


def test_cap_scales_clamps_only_what_is_too_large_for_its_distance():
    means = np.array([[0.0, 1.0, 0.0], [0.0, 4.0, 0.0]])
    g = GaussianMap.create(means, np.array([2.0, 0.5]), np.full((2, 3), 0.5), np.full(2, 0.5), isotropic=False,
                           dtype=torch.float64)
    cap_scales(g, torch.tensor([[-5.0, 0.0, 0.0], [5.0, 0.0, 0.0]], dtype=torch.float64), ratio=0.5)
    np.testing.assert_allclose(g.scales.detach().numpy(), [[0.5] * 3, [0.5] * 3], atol=1e-12)  # 2 m at 1 m: 0.5 m


def test_refinement_with_the_path_cap_keeps_every_gaussian_under_it(small):
    views = training_views(small["submap"], small["cfg"].rig.calibration.intrinsics, 1.0)
    cfg = RefineConfig(iterations=60, max_scale_path_ratio=0.1, far_field=False)
    refined, _ = refine_gaussians(small["submap"].gaussians, views, cfg, seed=0)
    path = torch.as_tensor(np.stack([v.T_world_cam[:3, 3] for v in views]), dtype=refined.means.dtype)
    d = distance_to_path(refined.means.detach(), path)
    assert (refined.scales.detach().max(dim=1).values <= 0.1 * d * (1 + 1e-5)).all()
