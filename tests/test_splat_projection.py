"""Gaussians -> screen space: the EWA projection against explicit 3x3 / 2x3 matrices (numpy, scipy)."""
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from onboard.geometry.se3 import make_pose, so3_exp
from onboard.splat import GaussianMap
from onboard.splat.projection import DILATION_PX2, project

FX, FY, CX, CY, W, H = 300.0, 280.0, 160.0, 118.0, 320, 240


@pytest.mark.parametrize("isotropic", [False, True])
def test_means_depths_and_conics_match_the_textbook_ewa_formula(isotropic):
    rng = np.random.default_rng(3)
    n = 50
    T_world_cam = make_pose(so3_exp(np.array([0.1, -0.2, 0.05])), np.array([0.3, -0.1, -0.5]))
    # Gaussians 2-6 m in front of the camera, inside the view (the field-of-view clamp does not act)
    p_cam = np.column_stack([rng.uniform(-0.3, 0.3, n), rng.uniform(-0.3, 0.3, n), np.ones(n)]) * rng.uniform(2, 6, (n, 1))
    means = p_cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
    scales = rng.uniform(0.02, 0.2, (n, 1 if isotropic else 3))
    quats = rng.normal(size=(n, 4))
    gm = GaussianMap.create(torch.from_numpy(means), torch.from_numpy(scales), torch.rand(n, 3, dtype=torch.float64),
                            torch.full((n,), 0.8, dtype=torch.float64), quats=torch.from_numpy(quats),
                            isotropic=isotropic, dtype=torch.float64)
    pr = project(gm, FX, FY, CX, CY, W, H, torch.from_numpy(T_world_cam))

    R_cw = T_world_cam[:3, :3].T
    for k in range(n):
        x, y, z = p_cam[k]
        J = np.array([[FX / z, 0, -FX * x / z**2], [0, FY / z, -FY * y / z**2]])
        w, qx, qy, qz = quats[k] / np.linalg.norm(quats[k])
        R = np.eye(3) if isotropic else Rotation.from_quat([qx, qy, qz, w]).as_matrix()
        S = np.diag(np.broadcast_to(scales[k], 3))
        cov = J @ R_cw @ (R @ S @ S @ R.T) @ R_cw.T @ J.T + DILATION_PX2 * np.eye(2)
        inv = np.linalg.inv(cov)
        np.testing.assert_allclose(pr.conics[k].detach().numpy(), [inv[0, 0], inv[0, 1], inv[1, 1]], rtol=1e-9)
        np.testing.assert_allclose(pr.means2d[k].detach().numpy(), [FX * x / z + CX, FY * y / z + CY], rtol=1e-12)
        assert pr.depths[k].item() == pytest.approx(z, rel=1e-12)
    assert bool(pr.visible.all()) and bool((pr.radii > 0).all())
