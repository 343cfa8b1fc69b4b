"""The projection of ``projection.py`` as numba kernels with a hand-written backward: the CPU
backend's fast path (``projection.project`` in torch stays the reference and serves the other
backends). Same arithmetic: camera-frame mean, EWA covariance through the clamped pinhole
Jacobian, 0.3 px^2 dilation, conic, opacity-aware radius. Parallel over Gaussians, float64, no
allocation inside the loops (small matrices live in per-Gaussian rows of scratch arrays); the
pose's gradient goes to one slot per Gaussian, summed afterwards.
"""

from __future__ import annotations

import numpy as np
import torch
from numba import njit, prange

from .projection import DILATION_PX2, NEAR_M


@njit(cache=True, inline="always")
def _mm(A, B, out):
    """out = A @ B for small dense matrices (no allocation)."""
    for r in range(A.shape[0]):
        for c in range(B.shape[1]):
            acc = 0.0
            for k in range(A.shape[1]):
                acc += A[r, k] * B[k, c]
            out[r, c] = acc


@njit(cache=True, inline="always")
def _mm_bt(A, B, out):
    """out = A @ B.T (no allocation)."""
    for r in range(A.shape[0]):
        for c in range(B.shape[0]):
            acc = 0.0
            for k in range(A.shape[1]):
                acc += A[r, k] * B[c, k]
            out[r, c] = acc


@njit(cache=True, inline="always")
def _mm_at(A, B, out):
    """out = A.T @ B (no allocation)."""
    for r in range(A.shape[1]):
        for c in range(B.shape[1]):
            acc = 0.0
            for k in range(A.shape[0]):
                acc += A[k, r] * B[k, c]
            out[r, c] = acc


@njit(cache=True, inline="always")
def _rotation(q, R):
    """Unit rotation of quaternion q (w, x, y, z) into R (3, 3); returns the normalised parts and the norm."""
    n = np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    w, x, y, z = q[0] / n, q[1] / n, q[2] / n, q[3] / n
    R[0, 0], R[0, 1], R[0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    R[1, 0], R[1, 1], R[1, 2] = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    R[2, 0], R[2, 1], R[2, 2] = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    return w, x, y, z, n


@njit(cache=True, inline="always")
def _limits(fx, fy, cx, cy, width, height):
    lim_x, lim_y = 1.3 * 0.5 * width / fx, 1.3 * 0.5 * height / fy
    mid_x, mid_y = 0.5 * width / fx - cx / fx, 0.5 * height / fy - cy / fy
    return mid_x - lim_x, mid_x + lim_x, mid_y - lim_y, mid_y + lim_y


@njit(cache=True, inline="always")
def _covariance(means, scales, quats, R_cw, t_cw, fx, fy, lims, i, J, R, M, W, V, cov):
    """Fill J, R, M = R diag(s), W = J R_cw, V = W M, cov = V V^T for Gaussian i; returns (x, y, z, tx, ty,
    clamped-ratios) of its camera-frame mean."""
    x = R_cw[0, 0] * means[i, 0] + R_cw[0, 1] * means[i, 1] + R_cw[0, 2] * means[i, 2] + t_cw[0]
    y = R_cw[1, 0] * means[i, 0] + R_cw[1, 1] * means[i, 1] + R_cw[1, 2] * means[i, 2] + t_cw[1]
    z = R_cw[2, 0] * means[i, 0] + R_cw[2, 1] * means[i, 1] + R_cw[2, 2] * means[i, 2] + t_cw[2]
    zs = z if z > NEAR_M else 1.0
    cl_x = min(max(x / zs, lims[0]), lims[1])
    cl_y = min(max(y / zs, lims[2]), lims[3])
    tx, ty = cl_x * zs, cl_y * zs
    J[0, 0], J[0, 1], J[0, 2] = fx / zs, 0.0, -fx * tx / (zs * zs)
    J[1, 0], J[1, 1], J[1, 2] = 0.0, fy / zs, -fy * ty / (zs * zs)
    _rotation(quats[i], R)
    for r in range(3):
        for c in range(3):
            M[r, c] = R[r, c] * scales[i, c]
    _mm(J, R_cw, W)
    _mm(W, M, V)
    _mm_bt(V, V, cov)
    return x, y, z, zs, tx, ty, cl_x, cl_y


@njit(parallel=True, cache=True)
def project_forward(means, scales, quats, opacities, R_cw, t_cw, fx, fy, cx, cy, width, height):
    """-> means2d (N, 2), conics (N, 3), depths (N,), radii (N,) int32 (0: not drawn)."""
    n = means.shape[0]
    means2d = np.zeros((n, 2))
    conics = np.zeros((n, 3))
    depths = np.zeros(n)
    radii = np.zeros(n, np.int32)
    lims = _limits(fx, fy, cx, cy, width, height)
    J, R, M = np.empty((n, 2, 3)), np.empty((n, 3, 3)), np.empty((n, 3, 3))
    W, V, cov = np.empty((n, 2, 3)), np.empty((n, 2, 3)), np.empty((n, 2, 2))
    for i in prange(n):
        x, y, z, zs, _, _, _, _ = _covariance(means, scales, quats, R_cw, t_cw, fx, fy, lims, i, J[i], R[i], M[i],
                                              W[i], V[i], cov[i])
        depths[i] = z
        if z <= NEAR_M:
            continue
        a, b, c = cov[i, 0, 0] + DILATION_PX2, cov[i, 0, 1], cov[i, 1, 1] + DILATION_PX2
        det = a * c - b * b
        if det <= 0:
            continue
        u, v = fx * x / z + cx, fy * y / z + cy
        means2d[i, 0], means2d[i, 1] = u, v
        conics[i, 0], conics[i, 1], conics[i, 2] = c / det, -b / det, a / det
        mid = 0.5 * (a + c)
        lam = mid + np.sqrt(max(mid * mid - det, 0.1))
        extent = np.sqrt(2 * np.log(max(255 * opacities[i], 1.0)))
        r = np.ceil(extent * np.sqrt(max(lam, 0.0)))
        if r > 0 and u + r > 0 and u - r < width and v + r > 0 and v - r < height:
            radii[i] = np.int32(r)
    return means2d, conics, depths, radii


@njit(parallel=True, cache=True)
def project_backward(means, scales, quats, R_cw, t_cw, fx, fy, cx, cy, width, height, g_means2d, g_conics,
                     g_depths):
    """-> d means (N, 3), d scales (N, 3), d quats (N, 4), d R_cw per Gaussian (N, 3, 3), d t_cw (N, 3)."""
    n = means.shape[0]
    d_means, d_scales, d_quats = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 4))
    d_R, d_t = np.zeros((n, 3, 3)), np.zeros((n, 3))
    lims = _limits(fx, fy, cx, cy, width, height)
    J, R, M = np.empty((n, 2, 3)), np.empty((n, 3, 3)), np.empty((n, 3, 3))
    W, V, cov = np.empty((n, 2, 3)), np.empty((n, 2, 3)), np.empty((n, 2, 2))
    Q, GQ, Gcov = np.empty((n, 2, 2)), np.empty((n, 2, 2)), np.empty((n, 2, 2))
    T23, G_W, G_J = np.empty((n, 2, 3)), np.empty((n, 2, 3)), np.empty((n, 2, 3))
    Sigma, G_Sigma, G_M = np.empty((n, 3, 3)), np.empty((n, 3, 3)), np.empty((n, 3, 3))
    T33 = np.empty((n, 3, 3))
    for i in prange(n):
        x, y, z, zs, tx, ty, cl_x, cl_y = _covariance(means, scales, quats, R_cw, t_cw, fx, fy, lims, i, J[i], R[i],
                                                      M[i], W[i], V[i], cov[i])
        gpx, gpy, gpz = 0.0, 0.0, g_depths[i]
        a, b, c = cov[i, 0, 0] + DILATION_PX2, cov[i, 0, 1], cov[i, 1, 1] + DILATION_PX2
        det = a * c - b * b
        if z > NEAR_M and det > 0:
            gu, gv = g_means2d[i, 0], g_means2d[i, 1]
            gpx += gu * fx / z
            gpy += gv * fy / z
            gpz += -gu * fx * x / (z * z) - gv * fy * y / (z * z)
            # conic = inverse(cov): dL/dcov = -Q dL/dQ Q (symmetric; the conic's b stands for two entries)
            q, gq, gc = Q[i], GQ[i], Gcov[i]
            q[0, 0], q[0, 1], q[1, 0], q[1, 1] = c / det, -b / det, -b / det, a / det
            gq[0, 0], gq[1, 1] = g_conics[i, 0], g_conics[i, 2]
            gq[0, 1] = gq[1, 0] = 0.5 * g_conics[i, 1]
            _mm(q, gq, cov[i])  # cov[i] is free from here on: scratch
            _mm(cov[i], q, gc)
            for r in range(2):
                for k in range(2):
                    gc[r, k] = -gc[r, k]
            # cov = W Sigma W^T, Sigma = M M^T
            _mm_bt(M[i], M[i], Sigma[i])
            _mm(gc, W[i], T23[i])  # Gcov W
            _mm_at(W[i], T23[i], G_Sigma[i])  # W^T Gcov W
            _mm(T23[i], Sigma[i], G_W[i])
            for r in range(2):
                for k in range(3):
                    G_W[i, r, k] *= 2.0
            _mm_bt(G_W[i], R_cw, G_J[i])  # G_W R_cw^T
            _mm_at(J[i], G_W[i], T33[i])  # J^T G_W
            for r in range(3):
                for k in range(3):
                    d_R[i, r, k] += T33[i, r, k]
            gj = G_J[i]
            gpz += (-fx / (z * z)) * gj[0, 0] + (2 * fx * tx / (z * z * z)) * gj[0, 2] \
                + (-fy / (z * z)) * gj[1, 1] + (2 * fy * ty / (z * z * z)) * gj[1, 2]
            g_tx = -fx / (z * z) * gj[0, 2]
            g_ty = -fy / (z * z) * gj[1, 2]
            if lims[0] < x / z < lims[1]:
                gpx += g_tx  # tx = x
            else:
                gpz += g_tx * cl_x  # tx = limit * z
            if lims[2] < y / z < lims[3]:
                gpy += g_ty
            else:
                gpz += g_ty * cl_y
            # M = R diag(s): dL/dM = 2 dL/dSigma M
            _mm(G_Sigma[i], M[i], G_M[i])
            gm, rr = G_M[i], R[i]
            for j in range(3):
                d_scales[i, j] = 2.0 * (rr[0, j] * gm[0, j] + rr[1, j] * gm[1, j] + rr[2, j] * gm[2, j])
            s0, s1, s2 = scales[i, 0], scales[i, 1], scales[i, 2]
            g = T33[i]  # dL/dR, scratch
            for r in range(3):
                g[r, 0], g[r, 1], g[r, 2] = 2.0 * gm[r, 0] * s0, 2.0 * gm[r, 1] * s1, 2.0 * gm[r, 2] * s2
            w, qx, qy, qz, qn = _rotation(quats[i], rr)
            gw = 2 * (-qz * g[0, 1] + qy * g[0, 2] + qz * g[1, 0] - qx * g[1, 2] - qy * g[2, 0] + qx * g[2, 1])
            gx = 2 * (qy * g[0, 1] + qz * g[0, 2] + qy * g[1, 0] - 2 * qx * g[1, 1] - w * g[1, 2] + qz * g[2, 0]
                      + w * g[2, 1] - 2 * qx * g[2, 2])
            gy = 2 * (-2 * qy * g[0, 0] + qx * g[0, 1] + w * g[0, 2] + qx * g[1, 0] + qz * g[1, 2] - w * g[2, 0]
                      + qz * g[2, 1] - 2 * qy * g[2, 2])
            gz = 2 * (-2 * qz * g[0, 0] - w * g[0, 1] + qx * g[0, 2] + w * g[1, 0] - 2 * qz * g[1, 1]
                      + qy * g[1, 2] + qx * g[2, 0] + qy * g[2, 1])
            dot = w * gw + qx * gx + qy * gy + qz * gz
            d_quats[i, 0] = (gw - w * dot) / qn
            d_quats[i, 1] = (gx - qx * dot) / qn
            d_quats[i, 2] = (gy - qy * dot) / qn
            d_quats[i, 3] = (gz - qz * dot) / qn
        for k in range(3):
            d_means[i, k] = R_cw[0, k] * gpx + R_cw[1, k] * gpy + R_cw[2, k] * gpz
            d_R[i, 0, k] += gpx * means[i, k]
            d_R[i, 1, k] += gpy * means[i, k]
            d_R[i, 2, k] += gpz * means[i, k]
        d_t[i, 0], d_t[i, 1], d_t[i, 2] = gpx, gpy, gpz
    return d_means, d_scales, d_quats, d_R, d_t


class ProjectCPU(torch.autograd.Function):
    """means (N, 3), scales (N, 3), unit quats (N, 4), opacities (N,), R_cw (3, 3), t_cw (3,), camera ->
    means2d (N, 2), conics (N, 3), depths (N,), radii (N,) int32. Float64 inside; outputs in the means' dtype."""

    @staticmethod
    def forward(ctx, means, scales, quats, opacities, R_cw, t_cw, camera):
        arrays = [t.detach().to(torch.float64).contiguous().numpy() for t in (means, scales, quats, R_cw, t_cw)]
        intr = (float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy), int(camera.width),
                int(camera.height))
        ops = opacities.detach().to(torch.float64).contiguous().numpy()
        means2d, conics, depths, radii = project_forward(arrays[0], arrays[1], arrays[2], ops, arrays[3], arrays[4],
                                                         *intr)
        ctx.saved = (arrays, intr, [t.dtype for t in (means, scales, quats, R_cw, t_cw)])
        out = [torch.from_numpy(a).to(means.dtype) for a in (means2d, conics, depths)]
        radii_t = torch.from_numpy(radii)
        ctx.mark_non_differentiable(radii_t)
        return out[0], out[1], out[2], radii_t

    @staticmethod
    def backward(ctx, g_means2d, g_conics, g_depths, _g_radii):
        arrays, intr, dtypes = ctx.saved
        grads = [g.detach().to(torch.float64).contiguous().numpy() for g in (g_means2d, g_conics, g_depths)]
        d_means, d_scales, d_quats, d_R, d_t = project_backward(*arrays, *intr, *grads)
        return (torch.from_numpy(d_means).to(dtypes[0]), torch.from_numpy(d_scales).to(dtypes[1]),
                torch.from_numpy(d_quats).to(dtypes[2]), None, torch.from_numpy(d_R.sum(axis=0)).to(dtypes[3]),
                torch.from_numpy(d_t.sum(axis=0)).to(dtypes[4]), None)
