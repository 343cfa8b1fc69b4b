"""The projection of ``projection.py`` as numba kernels with a hand-written backward (the ``cpu`` backend).

Same EWA formulas, clamps, dilation and radii as ``projection.project`` (the torch version stays the
reference backend's projection and this one's test oracle). Per Gaussian everything is scalar code
over prange: at 20k Gaussians torch spends ~10 ms on the per-op overhead of the ~60 small tensor
operations of a forward and backward, this ~2 ms. The camera's rotation and translation are inputs, so
the pose gradient leaves through torch (``camera_from_world`` and ``se3_exp``).
"""

from __future__ import annotations

import numpy as np
import torch
from numba import njit, prange

from .gaussians import GaussianMap
from .projection import DILATION_PX2, NEAR_M, Projected, camera_from_world, view_clamp


@njit(cache=True)
def _unit(q):
    """Quaternion (w, x, y, z), any norm -> (w, x, y, z) / |q| and 1 / |q| (|q| at least 1e-12, as in
    ``GaussianMap.rotations``)."""
    inv_norm = 1.0 / max(np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]), 1e-12)
    return (q[0] * inv_norm, q[1] * inv_norm, q[2] * inv_norm, q[3] * inv_norm), inv_norm


@njit(cache=True)
def _rotmat(q):
    """Unit quaternion (w, x, y, z) -> the 9 entries of R, row-major."""
    w, x, y, z = q
    return (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))


@njit(cache=True)
def _camera_point(m, R_cw, t_cw):
    return (R_cw[0, 0] * m[0] + R_cw[0, 1] * m[1] + R_cw[0, 2] * m[2] + t_cw[0],
            R_cw[1, 0] * m[0] + R_cw[1, 1] * m[1] + R_cw[1, 2] * m[2] + t_cw[1],
            R_cw[2, 0] * m[0] + R_cw[2, 1] * m[1] + R_cw[2, 2] * m[2] + t_cw[2])


@njit(cache=True)
def _jacobian_rows(px, py, z_safe, R_cw, fx, fy, lims):
    """Rows w0, w1 of J R_cw (3 each), the clamped ratios x/z, y/z and whether each is inside its clamp."""
    inv_z = 1.0 / z_safe
    rx, ry = px * inv_z, py * inv_z
    xr, yr = min(max(rx, lims[0]), lims[1]), min(max(ry, lims[2]), lims[3])
    w0 = (fx * inv_z * (R_cw[0, 0] - xr * R_cw[2, 0]), fx * inv_z * (R_cw[0, 1] - xr * R_cw[2, 1]),
          fx * inv_z * (R_cw[0, 2] - xr * R_cw[2, 2]))
    w1 = (fy * inv_z * (R_cw[1, 0] - yr * R_cw[2, 0]), fy * inv_z * (R_cw[1, 1] - yr * R_cw[2, 1]),
          fy * inv_z * (R_cw[1, 2] - yr * R_cw[2, 2]))
    return w0, w1, xr, yr, lims[0] <= rx <= lims[1], lims[2] <= ry <= lims[3]


@njit(cache=True)
def _screen_rows(w0, w1, R, s):
    """m0_j = (w0 . R[:, j]) s_j and m1_j likewise: the rows of J R_cw R S (3 each), and the dots w . R[:, j]."""
    d0 = (w0[0] * R[0] + w0[1] * R[3] + w0[2] * R[6], w0[0] * R[1] + w0[1] * R[4] + w0[2] * R[7],
          w0[0] * R[2] + w0[1] * R[5] + w0[2] * R[8])
    d1 = (w1[0] * R[0] + w1[1] * R[3] + w1[2] * R[6], w1[0] * R[1] + w1[1] * R[4] + w1[2] * R[7],
          w1[0] * R[2] + w1[1] * R[5] + w1[2] * R[8])
    return (d0[0] * s[0], d0[1] * s[1], d0[2] * s[2]), (d1[0] * s[0], d1[1] * s[1], d1[2] * s[2]), d0, d1


@njit(parallel=True, cache=True)
def project_forward(means, scales, quats, opacities, R_cw, t_cw, fx, fy, cx, cy, width, height, lims):
    """(N, 3) world means, (N, 3) scales, (N, 4) quaternions (normalised here), (N,) opacities, camera-from-world R (3, 3), t (3,),
    lims = ``projection.view_clamp`` -> means2d (N, 2) px, conics (N, 3), depths (N,) camera z, radii (N,) int32
    (0: not drawn)."""
    n = means.shape[0]
    dtype = means.dtype
    means2d = np.zeros((n, 2), dtype)
    conics = np.zeros((n, 3), dtype)
    depths = np.zeros(n, dtype)
    radii = np.zeros(n, np.int32)
    for g in prange(n):
        px, py, z = _camera_point(means[g], R_cw, t_cw)
        depths[g] = z
        in_front = z > NEAR_M
        z_safe = z if in_front else 1.0
        w0, w1 = _jacobian_rows(px, py, z_safe, R_cw, fx, fy, lims)[:2]
        m0, m1 = _screen_rows(w0, w1, _rotmat(_unit(quats[g])[0]), scales[g])[:2]
        a = m0[0] * m0[0] + m0[1] * m0[1] + m0[2] * m0[2] + DILATION_PX2
        b = m0[0] * m1[0] + m0[1] * m1[1] + m0[2] * m1[2]
        c = m1[0] * m1[0] + m1[1] * m1[1] + m1[2] * m1[2] + DILATION_PX2
        det = a * c - b * b
        ok = in_front and det > 0
        det_safe = det if ok else 1.0
        conics[g, 0], conics[g, 1], conics[g, 2] = c / det_safe, -b / det_safe, a / det_safe
        u, v = fx * px / z_safe + cx, fy * py / z_safe + cy
        means2d[g, 0], means2d[g, 1] = u, v
        mid = 0.5 * (a + c)
        lam = mid + np.sqrt(max(mid * mid - det, 0.1))
        extent = np.sqrt(2 * np.log(max(255 * opacities[g], 1.0)))  # in sigmas
        r = np.ceil(extent * np.sqrt(max(lam, 0.0)))
        on_screen = u + r > 0 and u - r < width and v + r > 0 and v - r < height
        if ok and on_screen and r > 0:
            radii[g] = int(r)
    return means2d, conics, depths, radii


@njit(parallel=True, cache=True)
def project_backward(means, scales, quats, R_cw, t_cw, fx, fy, lims, radii, g_means2d, g_conics, g_depths):
    """Gradients of the drawn Gaussians (radii > 0; the others get none from the rasterizer) -> means (N, 3),
    scales (N, 3), quats (N, 4) (through the normalisation), and the camera's in parts to be summed (C, 12): R_cw row-major, t_cw."""
    n = means.shape[0]
    dtype = means.dtype
    gm = np.zeros((n, 3), dtype)
    gs = np.zeros((n, 3), dtype)
    gq = np.zeros((n, 4), dtype)
    n_chunks = min(n, 64)  # a few per thread: the camera's share is summed per chunk, not kept per Gaussian
    gcam = np.zeros((n_chunks, 12), dtype)
    for chunk in prange(n_chunks):
        for g in range(chunk * n // n_chunks, (chunk + 1) * n // n_chunks):
            if radii[g] <= 0:
                continue
            m = means[g]
            px, py, z = _camera_point(m, R_cw, t_cw)
            z_safe = z  # drawn: in front
            inv_z = 1.0 / z_safe
            w0, w1, xr, yr, x_free, y_free = _jacobian_rows(px, py, z_safe, R_cw, fx, fy, lims)
            s = scales[g]
            q, inv_norm = _unit(quats[g])
            R = _rotmat(q)
            m0, m1, d0, d1 = _screen_rows(w0, w1, R, s)
            a = m0[0] * m0[0] + m0[1] * m0[1] + m0[2] * m0[2] + DILATION_PX2
            b = m0[0] * m1[0] + m0[1] * m1[1] + m0[2] * m1[2]
            c = m1[0] * m1[0] + m1[1] * m1[1] + m1[2] * m1[2] + DILATION_PX2
            det = a * c - b * b
            # conic (c, -b, a) / det -> the 2D covariance (a, b, c)
            gA, gB, gC = g_conics[g, 0], g_conics[g, 1], g_conics[g, 2]
            inv_det2 = 1.0 / (det * det)
            ga = (-gA * c * c + gB * b * c - gC * b * b) * inv_det2
            gb = (2 * gA * b * c - gB * (det + 2 * b * b) + 2 * gC * a * b) * inv_det2
            gc = (-gA * b * b + gB * a * b - gC * a * a) * inv_det2
            # a = |m0|^2, b = m0 . m1, c = |m1|^2 -> m0_j = d0_j s_j, m1_j = d1_j s_j (scalars and tuples only: an
            # array allocated per Gaussian would cost more than the arithmetic)
            gm0 = (2 * ga * m0[0] + gb * m1[0], 2 * ga * m0[1] + gb * m1[1], 2 * ga * m0[2] + gb * m1[2])
            gm1 = (gb * m0[0] + 2 * gc * m1[0], gb * m0[1] + 2 * gc * m1[1], gb * m0[2] + 2 * gc * m1[2])
            for j in range(3):
                gs[g, j] = gm0[j] * d0[j] + gm1[j] * d1[j]
            t0 = (gm0[0] * s[0], gm0[1] * s[1], gm0[2] * s[2])
            t1 = (gm1[0] * s[0], gm1[1] * s[1], gm1[2] * s[2])
            # d0_j = sum_i w0_i R[i, j]: to w0, w1 and to the Gaussian's rotation R (row-major)
            gw0 = (t0[0] * R[0] + t0[1] * R[1] + t0[2] * R[2], t0[0] * R[3] + t0[1] * R[4] + t0[2] * R[5],
                   t0[0] * R[6] + t0[1] * R[7] + t0[2] * R[8])
            gw1 = (t1[0] * R[0] + t1[1] * R[1] + t1[2] * R[2], t1[0] * R[3] + t1[1] * R[4] + t1[2] * R[5],
                   t1[0] * R[6] + t1[1] * R[7] + t1[2] * R[8])
            gR = (t0[0] * w0[0] + t1[0] * w1[0], t0[1] * w0[0] + t1[1] * w1[0], t0[2] * w0[0] + t1[2] * w1[0],
                  t0[0] * w0[1] + t1[0] * w1[1], t0[1] * w0[1] + t1[1] * w1[1], t0[2] * w0[1] + t1[2] * w1[1],
                  t0[0] * w0[2] + t1[0] * w1[2], t0[1] * w0[2] + t1[1] * w1[2], t0[2] * w0[2] + t1[2] * w1[2])
            w, x, y, zq = q
            gw = 2 * (-zq * gR[1] + y * gR[2] + zq * gR[3] - x * gR[5] - y * gR[6] + x * gR[7])
            gx = 2 * (y * gR[1] + zq * gR[2] + y * gR[3] - 2 * x * gR[4] - w * gR[5] + zq * gR[6] + w * gR[7]
                      - 2 * x * gR[8])
            gy = 2 * (-2 * y * gR[0] + x * gR[1] + w * gR[2] + x * gR[3] + zq * gR[5] - w * gR[6] + zq * gR[7]
                      - 2 * y * gR[8])
            gz = 2 * (-2 * zq * gR[0] - w * gR[1] + x * gR[2] + w * gR[3] - 2 * zq * gR[4] + y * gR[5]
                      + x * gR[6] + y * gR[7])
            # through q / |q|: (g - q (q . g)) / |q|, q the unit quaternion
            radial = w * gw + x * gx + y * gy + zq * gz
            gq[g, 0], gq[g, 1] = (gw - w * radial) * inv_norm, (gx - x * radial) * inv_norm
            gq[g, 2], gq[g, 3] = (gy - y * radial) * inv_norm, (gz - zq * radial) * inv_norm
            # w0 = fx inv_z (R_cw[0] - xr R_cw[2]), w1 = fy inv_z (R_cw[1] - yr R_cw[2])
            g_inv_z = 0.0
            g_xr = 0.0
            g_yr = 0.0
            for i in range(3):
                g_inv_z += gw0[i] * fx * (R_cw[0, i] - xr * R_cw[2, i]) + gw1[i] * fy * (R_cw[1, i] - yr * R_cw[2, i])
                g_xr -= gw0[i] * fx * inv_z * R_cw[2, i]
                g_yr -= gw1[i] * fy * inv_z * R_cw[2, i]
                gcam[chunk, i] += gw0[i] * fx * inv_z
                gcam[chunk, 3 + i] += gw1[i] * fy * inv_z
                gcam[chunk, 6 + i] -= (gw0[i] * fx * xr + gw1[i] * fy * yr) * inv_z
            # the ratios x/z, y/z (gradient only inside their clamp) and u = fx x / z + cx, v = fy y / z + cy
            gu, gv = g_means2d[g, 0], g_means2d[g, 1]
            g_rx = g_xr if x_free else 0.0
            g_ry = g_yr if y_free else 0.0
            g_px = (g_rx + gu * fx) * inv_z
            g_py = (g_ry + gv * fy) * inv_z
            g_inv_z += (g_rx + gu * fx) * px + (g_ry + gv * fy) * py
            g_pz = g_depths[g] - g_inv_z * inv_z * inv_z
            # p = R_cw m + t_cw
            gp = (g_px, g_py, g_pz)
            for i in range(3):
                gm[g, i] = R_cw[0, i] * gp[0] + R_cw[1, i] * gp[1] + R_cw[2, i] * gp[2]
                for k in range(3):
                    gcam[chunk, 3 * i + k] += gp[i] * m[k]
                gcam[chunk, 9 + i] += gp[i]
    return gm, gs, gq, gcam


class _ProjectCPU(torch.autograd.Function):
    """``project_forward`` / ``project_backward`` as an autograd function of means, scales, quats, R_cw, t_cw."""

    @staticmethod
    def forward(ctx, means, scales, quats, R_cw, t_cw, opacities, intrinsics, lims):
        arrays = [t.detach().contiguous().numpy() for t in (means, scales, quats, R_cw, t_cw)]
        fx, fy, cx, cy, width, height = intrinsics
        means2d, conics, depths, radii = project_forward(*arrays[:3], opacities.detach().contiguous().numpy(),
                                                         *arrays[3:], fx, fy, cx, cy, width, height, lims)
        ctx.saved = (arrays, fx, fy, lims, radii)
        radii_t = torch.from_numpy(radii)
        ctx.mark_non_differentiable(radii_t)
        return torch.from_numpy(means2d), torch.from_numpy(conics), torch.from_numpy(depths), radii_t

    @staticmethod
    def backward(ctx, g_means2d, g_conics, g_depths, _):
        arrays, fx, fy, lims, radii = ctx.saved
        dtype = arrays[0].dtype
        grads = [t.contiguous().numpy().astype(dtype, copy=False) for t in (g_means2d, g_conics, g_depths)]
        gm, gs, gq, gcam = project_backward(*arrays, fx, fy, lims, radii, *grads)
        cam = torch.from_numpy(gcam.sum(axis=0))
        return (torch.from_numpy(gm), torch.from_numpy(gs), torch.from_numpy(gq), cam[:9].reshape(3, 3), cam[9:],
                None, None, None)


def project_cpu(gaussians: GaussianMap, fx: float, fy: float, cx: float, cy: float, width: int, height: int,
                T_world_cam: torch.Tensor, pose_delta: torch.Tensor | None = None) -> Projected:
    """``projection.project`` in numba: the same outputs and gradients (to the map and to ``pose_delta``)."""
    dtype = gaussians.means.dtype
    T_cw = camera_from_world(T_world_cam.to(dtype), pose_delta)
    lims = np.array(view_clamp(fx, fy, cx, cy, width, height))
    # the kernels normalise the quaternions themselves (as gsplat's do): in torch, q / |q| and its backward took
    # ~6 ms at 200k Gaussians; an isotropic map's rotation is the identity (``GaussianMap.rotations``)
    quats = gaussians.rotations if gaussians.isotropic else gaussians.quats
    means2d, conics, depths, radii = _ProjectCPU.apply(
        gaussians.means, gaussians.scales, quats, T_cw[:3, :3], T_cw[:3, 3], gaussians.opacities,
        (float(fx), float(fy), float(cx), float(cy), int(width), int(height)), lims)
    return Projected(means2d, conics, depths, radii, radii > 0)
