"""offboard/refine/densification.py: Gaussians with a large view-space gradient are cloned when small and split when
large (the original 3DGS's rule), within the cap, with the optimizer kept in step; the statistic is the NDC gradient norm."""
import numpy as np
import torch

from offboard.refine.densification import GradientStats, densify, scene_extent
from onboard.geometry.camera import PinholeIntrinsics
from onboard.splat.gaussians import GaussianMap
from onboard.splat.render import render


def _map() -> GaussianMap:
    # 0: small and hot (cloned), 1: large and hot (split), 2: small and cold (kept as it is)
    return GaussianMap.create([[0.0, 0, 5], [1.0, 0, 5], [-1.0, 0, 5]], [[0.01] * 3, [0.5, 0.2, 0.1], [0.01] * 3],
                              np.full((3, 3), 0.5), [0.5, 0.5, 0.5], keyframe_ids=[7, 8, 9])


def _stats(grads) -> GradientStats:
    s = GradientStats(len(grads))
    s.sum[:] = torch.tensor(grads, dtype=torch.float64)
    s.count[:] = 1
    return s


def test_a_small_hot_gaussian_is_cloned_and_a_large_one_split():
    g = _map()
    optimizer = g.optimizer({"means": 1e-3, "log_scales": 1e-3, "quats": 1e-3, "colors": 1e-3,
                             "logit_opacities": 1e-3})
    g.means.sum().backward()
    optimizer.step()  # Adam state exists for every Gaussian
    cloned, split = densify(g, optimizer, _stats([1e-3, 1e-3, 0.0]), threshold=2e-4, extent=10.0,
                            percent_dense=0.01, max_gaussians=100, generator=torch.Generator().manual_seed(0))
    assert (cloned, split) == (1, 1) and len(g) == 5
    ids = g.keyframe_ids.tolist()
    assert sorted(ids) == [7, 7, 8, 8, 9]  # the split one is gone, its two halves carry its keyframe
    halves = g.log_scales.detach().exp()[torch.tensor(ids) == 8]
    np.testing.assert_allclose(halves.numpy(), np.tile([0.5, 0.2, 0.1], (2, 1)) / 1.6, rtol=1e-5)
    for group in optimizer.param_groups:
        p = group["params"][0]
        assert p is getattr(g, group["name"]) and p.shape[0] == 5
        state = optimizer.state.get(p)
        assert state is None or state["exp_avg"].shape == p.shape


def test_the_cap_keeps_the_largest_gradients():
    g = _map()
    cloned, split = densify(g, None, _stats([1e-3, 5e-3, 0.0]), threshold=2e-4, extent=10.0, percent_dense=0.01,
                            max_gaussians=4, generator=torch.Generator().manual_seed(0))
    assert (cloned, split) == (0, 1) and len(g) == 4


def test_the_statistic_is_the_ndc_gradient_of_the_visible_gaussians():
    cam = PinholeIntrinsics(50.0, 50.0, 31.5, 23.5, 64, 48)
    g = GaussianMap.create([[0.0, 0, 3], [0, 0, -3]], [0.1, 0.1], np.full((2, 3), 0.8), [0.9, 0.9])
    out = render(g, cam, np.eye(4))
    (out.color * torch.linspace(0, 1, 64)[None, :, None]).sum().backward()
    stats = GradientStats(2)
    stats.add(out, 64, 48)
    expected = (out.means2d.grad[0].double() * torch.tensor([32.0, 24.0], dtype=torch.float64)).norm()
    assert stats.count.tolist() == [1, 0]  # the one behind the camera is not seen
    assert float(stats.mean()[0]) == float(expected) > 0


def test_the_scene_extent_is_the_radius_of_the_keyframe_centers():
    assert scene_extent(np.array([[0.0, 0, 0], [2.0, 0, 0]])) == 1.1
    assert scene_extent(np.zeros((1, 3))) == 1.0
