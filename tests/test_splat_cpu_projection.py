"""The numba projection against the torch one (its oracle): outputs and the gradients of every input."""
import numpy as np
import pytest
import torch

from onboard.geometry.se3 import make_pose, so3_exp
from onboard.splat import GaussianMap
from onboard.splat.cpu_projection import project_cpu
from onboard.splat.projection import project

FX, FY, CX, CY, W, H = 300.0, 280.0, 160.0, 118.0, 320, 240


@pytest.mark.parametrize("isotropic", [False, True])
def test_numba_projection_equals_torch_with_gradients_to_the_map_and_the_pose(isotropic):
    """200 Gaussians: in view, far off-axis (the field-of-view clamp acts), behind the camera and inside the near
    plane (not drawn); every output and the gradient of a weighted sum of them to every input, pose included."""
    g = torch.Generator().manual_seed(5)
    n = 200
    rays = torch.cat([(torch.rand(n, 2, generator=g, dtype=torch.float64) - 0.5) * 3.0, torch.ones(n, 1,
                      dtype=torch.float64)], 1)
    z = torch.rand(n, 1, generator=g, dtype=torch.float64) * 8 - 1  # -1..7 m: some behind, some inside the near plane
    T_world_cam = torch.from_numpy(make_pose(so3_exp(np.array([0.1, -0.2, 0.05])), np.array([0.3, -0.1, -0.5])))
    p_cam = rays * z
    means = p_cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
    scales = 0.02 + 0.2 * torch.rand(n, 1 if isotropic else 3, generator=g, dtype=torch.float64)
    gm = GaussianMap.create(means, scales, torch.rand(n, 3, generator=g, dtype=torch.float64),
                            0.1 + 0.8 * torch.rand(n, generator=g, dtype=torch.float64),
                            quats=torch.randn(n, 4, generator=g, dtype=torch.float64), isotropic=isotropic,
                            dtype=torch.float64)
    ratios = (p_cam[:, :2] / p_cam[:, 2:]).abs()
    assert ((ratios[:, 0] > 0.7) & (z[:, 0] > 0.1)).sum() > 10  # the clamp (0.69 at this camera) acts on these
    w = [torch.rand(s, generator=g, dtype=torch.float64) for s in [(n, 2), (n, 3), (n,)]]
    results = []
    for fn in (project, project_cpu):
        delta = torch.zeros(6, dtype=torch.float64, requires_grad=True)
        for p in gm.parameters().values():
            p.grad = None
        pr = fn(gm, FX, FY, CX, CY, W, H, T_world_cam, delta)
        drawn = pr.radii > 0
        # only drawn Gaussians reach the rasterizer: the others' conics are placeholders in both
        loss = sum(((o * wi)[drawn]).sum() for o, wi in zip((pr.means2d, pr.conics, pr.depths), w))
        loss.backward()
        grads = [p.grad.clone() if p.grad is not None else torch.zeros_like(p) for p in gm.parameters().values()]
        results.append(([pr.means2d.detach(), pr.conics.detach()[drawn], pr.depths.detach(), pr.radii,
                         pr.visible], grads + [delta.grad.clone()]))
    (outs_t, grads_t), (outs_n, grads_n) = results
    assert 20 < int(outs_t[3].gt(0).sum()) < n
    for a, b in zip(outs_t, outs_n):
        torch.testing.assert_close(b, a, atol=1e-10, rtol=1e-10)
    for a, b in zip(grads_t, grads_n):
        torch.testing.assert_close(b, a, atol=1e-8, rtol=1e-8)
