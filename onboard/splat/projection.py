"""Gaussians -> screen space, in torch (autograd gives the gradients to the map and to the pose).

EWA splatting as in 3DGS: camera-frame mean, covariance R S S^T R^T seen through the Jacobian of
the pinhole projection (view-direction clamped at 1.3x the field of view), plus 0.3 px^2 of
screen-space dilation; conic = inverse 2D covariance.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch

from .gaussians import GaussianMap

NEAR_M = 0.05  # Gaussians closer to the camera plane are not drawn
DILATION_PX2 = 0.3


@dataclass
class Projected:
    """Screen-space Gaussians, N rows (invisible ones kept, flagged):

    means2d (N, 2) px (x, y); conics (N, 3) = (a, b, c) of the inverse covariance [[a, b], [b, c]];
    depths (N,) camera z, m; radii (N,) int px (0 = not drawn); visible (N,) bool.
    """

    means2d: torch.Tensor
    conics: torch.Tensor
    depths: torch.Tensor
    radii: torch.Tensor
    visible: torch.Tensor


def _skew(v: torch.Tensor) -> torch.Tensor:
    z = torch.zeros((), dtype=v.dtype)
    return torch.stack([torch.stack([z, -v[2], v[1]]), torch.stack([v[2], z, -v[0]]),
                        torch.stack([-v[1], v[0], z])])


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """Tangent (6,) = (rho, phi) -> (4, 4), differentiable, exact near zero (the convention of
    ``onboard.geometry.se3.se3_exp``)."""
    rho, phi = xi[:3], xi[3:]
    theta2 = (phi * phi).sum()
    small = theta2 < 1e-8
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = theta2_safe.sqrt()
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2_safe)
    c = torch.where(small, 1.0 / 6 - theta2 / 120, (theta - torch.sin(theta)) / (theta2_safe * theta))
    K = _skew(phi)
    eye = torch.eye(3, dtype=xi.dtype)
    R = eye + a * K + b * (K @ K)
    V = eye + b * K + c * (K @ K)
    top = torch.cat([R, (V @ rho)[:, None]], dim=1)
    return torch.cat([top, torch.tensor([[0.0, 0, 0, 1]], dtype=xi.dtype)], dim=0)


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """(N, 4) unit (w, x, y, z) -> (N, 3, 3)."""
    w, x, y, z = q.unbind(1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], dim=1).view(-1, 3, 3)


def camera_from_world(T_world_cam: torch.Tensor, pose_delta: Optional[torch.Tensor]) -> torch.Tensor:
    """T_cam_world of the camera ``T_world_cam @ exp(pose_delta)`` (pose_delta (6,) in the camera frame)."""
    T = T_world_cam if pose_delta is None else T_world_cam @ se3_exp(pose_delta)
    R, t = T[:3, :3], T[:3, 3]
    top = torch.cat([R.t(), (-R.t() @ t)[:, None]], dim=1)
    return torch.cat([top, torch.tensor([[0.0, 0, 0, 1]], dtype=T.dtype)], dim=0)


def view_clamp(fx: float, fy: float, cx: float, cy: float, width: int,
               height: int) -> tuple[float, float, float, float]:
    """Bounds (x_lo, x_hi, y_lo, y_hi) of the view directions x/z, y/z that the EWA Jacobian is taken at: 1.3x the
    half field of view around the image centre (as 3DGS), so that Gaussians far off-screen stay well-conditioned."""
    lim_x, lim_y = 1.3 * 0.5 * width / fx, 1.3 * 0.5 * height / fy
    return (-lim_x - cx / fx + 0.5 * width / fx, lim_x + 0.5 * width / fx - cx / fx,
            -lim_y - cy / fy + 0.5 * height / fy, lim_y + 0.5 * height / fy - cy / fy)


def project(gaussians: GaussianMap, fx: float, fy: float, cx: float, cy: float, width: int, height: int,
            T_world_cam: torch.Tensor, pose_delta: Optional[torch.Tensor] = None) -> Projected:
    """Project every Gaussian into the camera (OpenCV axes) of ``T_world_cam @ exp(pose_delta)``.

    The radius is where the Gaussian's alpha falls under 1/255 along its major axis (so it depends on
    the opacity; 3DGS uses a fixed 3 sigma): nothing beyond it is drawn by any backend."""
    dtype = gaussians.means.dtype
    T_cw = camera_from_world(T_world_cam.to(dtype), pose_delta)
    R_cw, t_cw = T_cw[:3, :3], T_cw[:3, 3]
    p = gaussians.means @ R_cw.t() + t_cw  # (N, 3)
    z = p[:, 2]
    in_front = z > NEAR_M
    z_safe = torch.where(in_front, z, torch.ones_like(z))
    x_lo, x_hi, y_lo, y_hi = view_clamp(fx, fy, cx, cy, width, height)
    tx = (p[:, 0] / z_safe).clamp(x_lo, x_hi) * z_safe
    ty = (p[:, 1] / z_safe).clamp(y_lo, y_hi) * z_safe
    # W = J R_cw, the Jacobian of the pinhole (rows fx/z (1, 0, -tx/z), fy/z (0, 1, -ty/z)) times the rotation,
    # written out row by row: J is mostly zeros and (N, 2, 3) batched products are slow on CPU
    inv_z = 1.0 / z_safe
    w0 = (fx * inv_z)[:, None] * (R_cw[0] - (tx * inv_z)[:, None] * R_cw[2])  # (N, 3)
    w1 = (fy * inv_z)[:, None] * (R_cw[1] - (ty * inv_z)[:, None] * R_cw[2])
    # cov2d = W (R S)(R S)^T W^T = (W R S)(W R S)^T: rows of W R S are (w R) * s
    R = quat_to_rotmat(gaussians.rotations)
    scales = gaussians.scales
    m0 = torch.einsum("ni,nij->nj", w0, R) * scales
    m1 = torch.einsum("ni,nij->nj", w1, R) * scales
    a = (m0 * m0).sum(1) + DILATION_PX2
    b = (m0 * m1).sum(1)
    c = (m1 * m1).sum(1) + DILATION_PX2
    det = a * c - b * b
    ok = in_front & (det > 0)
    det_safe = torch.where(ok, det, torch.ones_like(det))
    conics = torch.stack([c / det_safe, -b / det_safe, a / det_safe], dim=1)
    u = fx * p[:, 0] / z_safe + cx
    v = fy * p[:, 1] / z_safe + cy
    means2d = torch.stack([u, v], dim=1)
    with torch.no_grad():
        mid = 0.5 * (a + c)
        lam = mid + (mid * mid - det).clamp_min(0.1).sqrt()
        extent = (2 * torch.log((255 * gaussians.opacities.detach()).clamp_min(1.0))).sqrt()  # in sigmas
        radii = torch.ceil(extent * lam.clamp_min(0).sqrt())
        on_screen = (u + radii > 0) & (u - radii < width) & (v + radii > 0) & (v - radii < height)
        visible = ok & on_screen & (radii > 0)
        radii = torch.where(visible, radii, torch.zeros_like(radii)).to(torch.int32)
    return Projected(means2d, conics, z, radii, visible)
