"""Gaussian mapping: seeding only where the map is empty, wrong or too coarse for the view, a map fitted to two views
reproducing a third,
pruning, a stop ending the iterations (the live time budget), the keyframe window, SSIM against scikit-image and its gradient against finite differences."""
import numpy as np
import pytest
import torch
from skimage.metrics import structural_similarity

from offboard.evaluation.image_metrics import psnr
from onboard.config import MappingConfig
from onboard.mapping.losses import ssim
from onboard.mapping.mapper import GaussianMapper
from onboard.mapping.ops import prune, sanitize_gradients
from onboard.mapping.seeding import coarse_gaussians, footprint_ratio, seed_gaussians, seed_mask
from onboard.mapping.window import select_window
from onboard.splat import GaussianMap, render

from .gs_scene import pose, rendered_view, textured_scene


@pytest.fixture(scope="module")
def scene():
    return textured_scene()


def test_an_empty_map_is_seeded_at_every_stride_pixel_with_depth(scene):
    view = rendered_view(scene, pose())
    cfg = MappingConfig(seed_stride_px=4)
    mask = seed_mask(view, None, cfg)
    expected = torch.zeros_like(mask)
    expected[2::4, 2::4] = view.depth[2::4, 2::4] > 0
    assert torch.equal(mask, expected) and mask.sum() > 1000
    g = seed_gaussians(view, None, cfg)
    assert len(g) == int(mask.sum()) and g.isotropic
    # radius: seed_radius_px (2) pixels' footprint; centres on the surfaces (z = 3 m wall, z = 2.2 m box; the rendered 'stereo'
    # depth blends the two along the box's edges)
    z = g.means[:, 2].detach().numpy()
    assert np.mean(np.isclose(z, 3.0, atol=0.02) | np.isclose(z, 2.2, atol=0.02)) > 0.9
    np.testing.assert_allclose(g.scales[:, 0].detach().numpy(), 2 * z / 120.0, rtol=0.02)
    np.testing.assert_allclose(g.opacities.detach().numpy(), 0.5, rtol=1e-5)
    assert (g.keyframe_ids == view.keyframe_id).all()


def test_seeds_go_only_where_the_map_is_empty_or_wrong(scene):
    view = rendered_view(scene, pose())
    cfg = MappingConfig(seed_stride_px=2)
    with torch.no_grad():
        complete = render(scene, view.camera, view.T_world_cam)
    assert seed_mask(view, complete, cfg).sum() == 0  # the map explains the view: nothing to seed
    wall_only = scene.select(scene.means[:, 2].detach() > 2.5)  # the box is missing: the map is wrong there
    with torch.no_grad():
        wrong = render(wall_only, view.camera, view.T_world_cam)
    mask = seed_mask(view, wrong, cfg)
    box = (view.depth > 0) & (view.depth < 2.5)
    assert mask.sum() > 100 and (mask & box).sum() > 0.9 * mask.sum()  # the seeds on the box (its edges blend)
    assert mask.sum() >= 0.9 * box[1::2, 1::2].sum()  # and (nearly) all of the box, its edges aside


def test_depth_beyond_the_limit_is_not_seeded(scene):
    view = rendered_view(scene, pose())
    assert seed_mask(view, None, MappingConfig(seed_max_depth_m=2.5)).sum() == \
        seed_mask(view, None, MappingConfig())[view.depth < 2.5].sum()


def test_a_surface_mapped_from_afar_is_seeded_anew_when_seen_closer(scene):
    far, near = rendered_view(scene, pose(0, 0, -3), 0), rendered_view(scene, pose(0.1, 0, 1.5), 1)
    beside_far = rendered_view(scene, pose(0.3, 0, -3), 2)
    held_out = rendered_view(scene, pose(0.0, 0.05, 1.4), 3)
    quality = {}
    for coarse_ratio in (2.0, 0.0):
        mapper = GaussianMapper(MappingConfig(iterations=10, window_random=0, seed_coarse_ratio=coarse_ratio), seed=0)
        mapper.add_keyframe(far)  # the wall 6 m away: seeds of 0.1 m
        cfg, g = mapper.cfg, mapper.gaussians
        with torch.no_grad():
            rendered = mapper.render(near)
        covered = rendered.silhouette > 0.5
        ratio = footprint_ratio(g, near, cfg)
        # 1.5 m away a seed is 4x smaller (more, as the far ones grew), from the same distance the same size
        assert float(ratio[covered].median()) > 3.5
        assert 0.8 < float(footprint_ratio(g, beside_far, cfg)[covered].median()) < 1.3
        with torch.no_grad():
            beside = mapper.render(beside_far)
        assert seed_mask(beside_far, beside, cfg, footprint_ratio(g, beside_far, cfg)).sum() == \
            seed_mask(beside_far, beside, cfg).sum()  # nothing coarse there: only where the map is empty or wrong
        without = int(seed_mask(near, rendered, cfg).sum())
        assert without < 0.05 * near.valid_depth[1::2, 1::2].sum()  # the map covers the near view at the right depth
        seeded = int(seed_mask(near, rendered, cfg, ratio).sum())
        replaced = coarse_gaussians(g, near, rendered, ratio, cfg)
        if coarse_ratio:
            assert seeded > 0.95 * near.valid_depth[1::2, 1::2].sum()
            # replaced: coarse Gaussians on the wall the near view sees, none outside it
            centres = g.means[replaced].detach().numpy()
            assert replaced.sum() > 50 and (np.abs(centres[:, 0] - 0.1) < 1.2).all() and (np.abs(centres[:, 1]) < 1.0).all()
        else:
            assert seeded == without and not replaced.any()
        n_before = len(mapper)
        step = mapper.add_keyframe(near)
        assert len(mapper) == n_before + step.seeded - step.pruned
        with torch.no_grad():
            out = mapper.render(held_out)
        mask = out.silhouette.numpy() > 0.99
        quality[coarse_ratio] = psnr(np.clip(out.color.numpy(), 0, 1), held_out.image.numpy(), mask)
    assert quality[2.0] > quality[0.0] + 2.0, quality  # the far seeds blur the wall seen from close


def test_a_map_fitted_to_two_views_reproduces_a_third(scene):
    a, b = rendered_view(scene, pose(-0.15, 0, 0, 0, -2, 0), 0), rendered_view(scene, pose(0.15, 0.05, 0, 0, 2, 0), 1)
    held_out = rendered_view(scene, pose(0.0, 0.02, 0.1, 0, 0, 0), 2)
    mapper = GaussianMapper(MappingConfig(iterations=60, window_random=0), seed=0)
    before = None
    for view in (a, b):
        mapper.add_keyframe(view)
        if before is None:
            with torch.no_grad():
                before = mapper.render(held_out)
    with torch.no_grad():
        out = mapper.render(held_out)
    mask = out.silhouette.numpy() > 0.99
    assert mask.mean() > 0.8
    real = held_out.image.numpy()
    quality = psnr(np.clip(out.color.numpy(), 0, 1), real, mask)
    assert quality > 19.0, quality
    assert quality > psnr(np.clip(before.color.numpy(), 0, 1), real, mask)  # the second view helped


def test_prune_removes_faint_and_overgrown_gaussians_with_their_moments():
    g = GaussianMap.create(np.zeros((4, 3)) + [0, 0, 3], [0.1, 0.1, 0.1, 0.1], np.full((4, 3), 0.5),
                           [0.001, 0.5, 0.5, 0.9], isotropic=True)
    seeds = torch.log(torch.tensor([0.1, 0.1, 0.005, 0.05]))  # the third has grown 20x, the fourth 2x
    opt = g.optimizer({"means": 0.1})
    g.means.grad = torch.ones_like(g.means)
    opt.step()
    kept, removed = prune(g, seeds, 0.005, 10.0, opt)
    assert removed == 2 and len(g) == 2 and torch.equal(kept, seeds[[1, 3]])
    assert opt.state[g.means]["exp_avg"].shape == (2, 3)


def test_non_finite_gradients_and_gaussians_never_poison_the_map(scene):
    mapper = GaussianMapper(MappingConfig(iterations=3))
    mapper.add_keyframe(rendered_view(scene, pose(), 0))
    n = len(mapper)
    g = mapper.gaussians
    g.means.grad = torch.full_like(g.means, float("nan"))
    g.log_scales.grad = torch.full_like(g.log_scales, float("inf"))
    sanitize_gradients(g)
    assert torch.count_nonzero(g.means.grad) == 0 and torch.count_nonzero(g.log_scales.grad) == 0
    with torch.no_grad():
        g.means[:7] = float("nan")  # however it came there: the next keyframe heals the map and maps on
    step = mapper.add_keyframe(rendered_view(scene, pose(0.02), 1))
    assert len(mapper) == step.gaussians and step.gaussians >= n - 7
    assert torch.isfinite(mapper.gaussians.means).all() and np.isfinite(step.loss)


def test_a_stop_ends_the_iterations_after_the_fewest(scene):
    mapper = GaussianMapper(MappingConfig(iterations=12))
    assert mapper.add_keyframe(rendered_view(scene, pose(), 0)).iterations == 12
    asked = []
    step = mapper.add_keyframe(rendered_view(scene, pose(0.02), 1), stop=lambda: asked.append(1) or len(asked) > 2,
                               min_iterations=3)
    assert step.iterations == 3 + 2 and len(asked) == 3  # asked only once the fewest had run


def test_the_window_takes_the_most_overlapping_keyframes_and_random_older_ones(scene):
    newest = rendered_view(scene, pose(0, 0, 0), 10)
    near = [rendered_view(scene, pose(0.05 * i, 0, 0), i) for i in range(1, 4)]
    away = [rendered_view(scene, pose(0, 0, 0, 0, 180, 0), i) for i in range(4, 8)]  # see none of its points
    window = select_window(newest, near + away, 2, 1, np.random.default_rng(0))
    ids = [v.keyframe_id for v in window]
    assert ids[:3] == [10, 1, 2] and len(ids) == 4 and ids[3] in {3, 4, 5, 6, 7}


def test_ssim_matches_scikit_image_and_its_gradient_finite_differences():
    g = torch.Generator().manual_seed(0)
    a = torch.rand(30, 40, 3, generator=g, dtype=torch.float64)
    b = (a + 0.1 * torch.randn(30, 40, 3, generator=g, dtype=torch.float64)).clamp(0, 1)
    ours = float(ssim(a, b))
    # scikit-image's mean over the interior (its borders are reflected, ours zero-padded)
    _, full = structural_similarity(a.numpy(), b.numpy(), data_range=1.0, gaussian_weights=True, sigma=1.5,
                                    use_sample_covariance=False, channel_axis=2, full=True)
    assert abs(ours - full.mean()) < 0.01
    a.requires_grad_(True)
    ssim(a, b).backward()
    for i in [(10, 20, 1), (0, 0, 2), (29, 39, 0)]:
        up, down = a.detach().clone(), a.detach().clone()
        up[i] += 1e-3
        down[i] -= 1e-3
        fd = (float(ssim(up, b)) - float(ssim(down, b))) / 2e-3
        assert abs(float(a.grad[i]) - fd) < 1e-3 * max(1e-3, abs(fd)) + 2e-6
