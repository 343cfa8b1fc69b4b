"""The projection of ``projection.py`` as numba kernels with a hand-written backward (the ``cpu`` backend).

Same EWA formulas, clamps, dilation and radii as ``projection.project`` (the torch version stays the
reference backend's projection and this one's test oracle). The camera's rotation and translation are
inputs, so the pose gradient leaves through torch (``camera_from_world`` and ``se3_exp``).

Each kernel is a loop over Gaussians written for LLVM to vectorize (4 Gaussians per AVX2 vector; on the AMD EPYC of
late 2026-12-16 LLVM's cost model vectorizes the forward and leaves the backward scalar, ~8 ms at 200k Gaussians,
with its outputs in rows or planes alike), run in chunks on prange's threads: per Gaussian only scalars and tuples
(an array allocated per Gaussian would cost more than the arithmetic), every test a select, the camera as scalars
hoisted out of the loop, arrays read through flat unsigned indices (no negative-index wrap, so the accesses are
affine) and the log of the radius taken by numpy beforehand. LLVM gives up on a loop whose memory accesses need more
than 16 run-time checks (its default), and these read 4-7 arrays at 2-4 offsets each: ``_VECTORIZE_OPTIONS`` raises
the limits at import, before anything compiles (it affects only whether a loop gets a vectorized version, never what
a loop computes).
"""

from __future__ import annotations

import llvmlite.binding
import numpy as np
import torch
from numba import njit, prange

from .cpu_kernel import alpha_limits
from .gaussians import GaussianMap
from .projection import DILATION_PX2, NEAR_M, Projected, camera_from_world, view_clamp

_VECTORIZE_OPTIONS = ("-vectorize-scev-check-threshold=64", "-runtime-memory-check-threshold=32")
for _option in _VECTORIZE_OPTIONS:
    llvmlite.binding.set_option("", _option)

_CHUNKS = 64  # a few per thread: the camera's gradient is summed per chunk, not kept per Gaussian
_U1, _U2, _U3, _U4 = np.uint64(1), np.uint64(2), np.uint64(3), np.uint64(4)


@njit(cache=True, inline="always")
def _rotation(qw, qx, qy, qz):
    """Quaternion (w, x, y, z), any norm -> the unit quaternion, 1 / |q| (|q| at least 1e-12, as in
    ``GaussianMap.rotations``) and the 9 entries of its rotation, row-major."""
    inv_norm = 1.0 / max(np.sqrt(qw * qw + qx * qx + qy * qy + qz * qz), 1e-12)
    w, x, y, z = qw * inv_norm, qx * inv_norm, qy * inv_norm, qz * inv_norm
    R = (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
         2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
         2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))
    return (w, x, y, z), inv_norm, R


@njit(cache=True, inline="always")
def _screen(mx, my, mz, s0, s1, s2, R, cam, fx, fy, lims, drawn):
    """The EWA covariance of one Gaussian. cam: camera-from-world R (9, row-major) and t (3); z is replaced by 1
    where it is not beyond the near plane or ``drawn`` is false (such a Gaussian stays finite). -> camera point
    (px, py, z), z_safe, the clamped ratios x/z, y/z and whether each is inside its clamp, rows w0, w1 of J R_cw,
    the dots d0, d1 of w0, w1 with R's columns, the rows m0, m1 = d s of J R_cw R S and the 2D covariance (a, b, c)
    with the dilation."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22, t0, t1, t2 = cam
    px = r00 * mx + r01 * my + r02 * mz + t0
    py = r10 * mx + r11 * my + r12 * mz + t1
    z = r20 * mx + r21 * my + r22 * mz + t2
    z_safe = z if drawn & (z > NEAR_M) else 1.0
    inv_z = 1.0 / z_safe
    rx, ry = px * inv_z, py * inv_z
    xr, yr = min(max(rx, lims[0]), lims[1]), min(max(ry, lims[2]), lims[3])
    x_free, y_free = (lims[0] <= rx) & (rx <= lims[1]), (lims[2] <= ry) & (ry <= lims[3])
    fxz, fyz = fx * inv_z, fy * inv_z
    w0 = (fxz * (r00 - xr * r20), fxz * (r01 - xr * r21), fxz * (r02 - xr * r22))
    w1 = (fyz * (r10 - yr * r20), fyz * (r11 - yr * r21), fyz * (r12 - yr * r22))
    d0 = (w0[0] * R[0] + w0[1] * R[3] + w0[2] * R[6], w0[0] * R[1] + w0[1] * R[4] + w0[2] * R[7],
          w0[0] * R[2] + w0[1] * R[5] + w0[2] * R[8])
    d1 = (w1[0] * R[0] + w1[1] * R[3] + w1[2] * R[6], w1[0] * R[1] + w1[1] * R[4] + w1[2] * R[7],
          w1[0] * R[2] + w1[1] * R[5] + w1[2] * R[8])
    m0 = (d0[0] * s0, d0[1] * s1, d0[2] * s2)
    m1 = (d1[0] * s0, d1[1] * s1, d1[2] * s2)
    a = m0[0] * m0[0] + m0[1] * m0[1] + m0[2] * m0[2] + DILATION_PX2
    b = m0[0] * m1[0] + m0[1] * m1[1] + m0[2] * m1[2]
    c = m1[0] * m1[0] + m1[1] * m1[1] + m1[2] * m1[2] + DILATION_PX2
    return (px, py, z), z_safe, xr, yr, x_free, y_free, w0, w1, d0, d1, m0, m1, (a, b, c)


def _camera(R_cw, t_cw):
    """camera-from-world R (3, 3), t (3,) -> the 12 scalars ``_screen`` takes."""
    return tuple(float(v) for v in np.concatenate([R_cw.reshape(9), t_cw]))


@njit(cache=True, fastmath=True, error_model="numpy")
def _forward_range(lo, hi, means, scales, quats, limits, cam, fx, fy, cx, cy, width, height, lims, means2d, conics,
                   depths, radii):
    """Gaussians lo .. hi - 1 (flat (N * k,) arrays; limits: ``cpu_kernel.alpha_limits``): the outputs of
    ``project_forward``, one vectorized loop."""
    for g in range(np.uint64(lo), np.uint64(hi)):
        g2, g3 = g * _U2, g * _U3
        _, _, R = _rotation(quats[g * _U4], quats[g * _U4 + _U1], quats[g * _U4 + _U2], quats[g * _U4 + _U3])
        p, z_safe, _, _, _, _, _, _, _, _, _, _, (a, b, c) = _screen(
            means[g3], means[g3 + _U1], means[g3 + _U2], scales[g3], scales[g3 + _U1], scales[g3 + _U2], R, cam,
            fx, fy, lims, True)
        depths[g] = p[2]
        det = a * c - b * b
        ok = (p[2] > NEAR_M) & (det > 0)
        det_safe = det if ok else 1.0
        conics[g3], conics[g3 + _U1], conics[g3 + _U2] = c / det_safe, -b / det_safe, a / det_safe
        u, v = fx * p[0] / z_safe + cx, fy * p[1] / z_safe + cy
        means2d[g2], means2d[g2 + _U1] = u, v
        mid = 0.5 * (a + c)
        lam = mid + np.sqrt(max(mid * mid - det, 0.1))
        r = np.ceil(np.sqrt(limits[g]) * np.sqrt(max(lam, 0.0)))  # the extent in sigmas times the sigma
        on_screen = (u + r > 0) & (u - r < width) & (v + r > 0) & (v - r < height)
        radii[g] = np.int32(r) if ok & on_screen & (r > 0) else np.int32(0)


@njit(parallel=True, cache=True)
def project_forward(means, scales, quats, limits, cam, fx, fy, cx, cy, width, height, lims):
    """(N, 3) world means, (N, 3) scales, (N, 4) quaternions (normalised here), (N,) ``cpu_kernel.alpha_limits``,
    cam = ``_camera(R_cw, t_cw)``, lims = ``projection.view_clamp`` -> means2d (N, 2) px, conics (N, 3), depths (N,)
    camera z, radii (N,) int32 (0: not drawn)."""
    n = means.shape[0]
    dtype = means.dtype
    means2d = np.zeros((n, 2), dtype)
    conics = np.zeros((n, 3), dtype)
    depths = np.zeros(n, dtype)
    radii = np.zeros(n, np.int32)
    flat = (means.reshape(n * 3), scales.reshape(n * 3), quats.reshape(n * 4))
    for chunk in prange(_CHUNKS):
        _forward_range(chunk * n // _CHUNKS, (chunk + 1) * n // _CHUNKS, *flat, limits, cam, fx, fy, cx, cy,
                       width, height, lims, means2d.reshape(n * 2), conics.reshape(n * 3), depths, radii)
    return means2d, conics, depths, radii


@njit(cache=True, fastmath=True, error_model="numpy")
def _backward_range(lo, hi, means, scales, quats, radii, g_means2d, g_conics, g_depths, cam, fx, fy, lims, out):
    """Gaussians lo .. hi - 1 (flat (N * k,) arrays): their gradients into out (N * 10,): means (3), scales (3),
    quats (4); -> the camera's gradient summed over them (12: R_cw row-major, t_cw), in float64. One vectorized
    loop; a Gaussian that is not drawn counts as one with zero incoming gradients."""
    c0 = c1 = c2 = c3 = c4 = c5 = c6 = c7 = c8 = c9 = c10 = c11 = 0.0
    r00, r01, r02, r10, r11, r12, r20, r21, r22, _, _, _ = cam
    for g in range(np.uint64(lo), np.uint64(hi)):
        g2, g3, g4 = g * _U2, g * _U3, g * _U4
        drawn = radii[g] > 0
        mx, my, mz = means[g3], means[g3 + _U1], means[g3 + _U2]
        s0, s1, s2 = scales[g3], scales[g3 + _U1], scales[g3 + _U2]
        (w, x, y, zq), inv_norm, R = _rotation(quats[g4], quats[g4 + _U1], quats[g4 + _U2], quats[g4 + _U3])
        (px, py, _), z_safe, xr, yr, x_free, y_free, w0, w1, d0, d1, m0, m1, (a, b, c) = _screen(
            mx, my, mz, s0, s1, s2, R, cam, fx, fy, lims, drawn)
        inv_z = 1.0 / z_safe
        det = a * c - b * b if drawn else 1.0
        # conic (c, -b, a) / det -> the 2D covariance (a, b, c)
        gA = g_conics[g3] if drawn else 0.0
        gB = g_conics[g3 + _U1] if drawn else 0.0
        gC = g_conics[g3 + _U2] if drawn else 0.0
        inv_det2 = 1.0 / (det * det)
        ga = (-gA * c * c + gB * b * c - gC * b * b) * inv_det2
        gb = (2 * gA * b * c - gB * (det + 2 * b * b) + 2 * gC * a * b) * inv_det2
        gc = (-gA * b * b + gB * a * b - gC * a * a) * inv_det2
        # a = |m0|^2, b = m0 . m1, c = |m1|^2 -> m0_j = d0_j s_j, m1_j = d1_j s_j
        gm0 = (2 * ga * m0[0] + gb * m1[0], 2 * ga * m0[1] + gb * m1[1], 2 * ga * m0[2] + gb * m1[2])
        gm1 = (gb * m0[0] + 2 * gc * m1[0], gb * m0[1] + 2 * gc * m1[1], gb * m0[2] + 2 * gc * m1[2])
        k = g * np.uint64(10)
        out[k + _U3] = gm0[0] * d0[0] + gm1[0] * d1[0]
        out[k + _U4] = gm0[1] * d0[1] + gm1[1] * d1[1]
        out[k + np.uint64(5)] = gm0[2] * d0[2] + gm1[2] * d1[2]
        t0 = (gm0[0] * s0, gm0[1] * s1, gm0[2] * s2)
        t1 = (gm1[0] * s0, gm1[1] * s1, gm1[2] * s2)
        # d0_j = sum_i w0_i R[i, j]: to w0, w1 and to the Gaussian's rotation R (row-major)
        gw0 = (t0[0] * R[0] + t0[1] * R[1] + t0[2] * R[2], t0[0] * R[3] + t0[1] * R[4] + t0[2] * R[5],
               t0[0] * R[6] + t0[1] * R[7] + t0[2] * R[8])
        gw1 = (t1[0] * R[0] + t1[1] * R[1] + t1[2] * R[2], t1[0] * R[3] + t1[1] * R[4] + t1[2] * R[5],
               t1[0] * R[6] + t1[1] * R[7] + t1[2] * R[8])
        gR = (t0[0] * w0[0] + t1[0] * w1[0], t0[1] * w0[0] + t1[1] * w1[0], t0[2] * w0[0] + t1[2] * w1[0],
              t0[0] * w0[1] + t1[0] * w1[1], t0[1] * w0[1] + t1[1] * w1[1], t0[2] * w0[1] + t1[2] * w1[1],
              t0[0] * w0[2] + t1[0] * w1[2], t0[1] * w0[2] + t1[1] * w1[2], t0[2] * w0[2] + t1[2] * w1[2])
        gw = 2 * (-zq * gR[1] + y * gR[2] + zq * gR[3] - x * gR[5] - y * gR[6] + x * gR[7])
        gx = 2 * (y * gR[1] + zq * gR[2] + y * gR[3] - 2 * x * gR[4] - w * gR[5] + zq * gR[6] + w * gR[7]
                  - 2 * x * gR[8])
        gy = 2 * (-2 * y * gR[0] + x * gR[1] + w * gR[2] + x * gR[3] + zq * gR[5] - w * gR[6] + zq * gR[7]
                  - 2 * y * gR[8])
        gz = 2 * (-2 * zq * gR[0] - w * gR[1] + x * gR[2] + w * gR[3] - 2 * zq * gR[4] + y * gR[5]
                  + x * gR[6] + y * gR[7])
        # through q / |q|: (g - q (q . g)) / |q|, q the unit quaternion
        radial = w * gw + x * gx + y * gy + zq * gz
        out[k + np.uint64(6)], out[k + np.uint64(7)] = (gw - w * radial) * inv_norm, (gx - x * radial) * inv_norm
        out[k + np.uint64(8)], out[k + np.uint64(9)] = (gy - y * radial) * inv_norm, (gz - zq * radial) * inv_norm
        # w0 = fx inv_z (R_cw[0] - xr R_cw[2]), w1 = fy inv_z (R_cw[1] - yr R_cw[2]): A, B the gradients of
        # w0 / (R_cw[0] - xr R_cw[2]) and of w1 / (R_cw[1] - yr R_cw[2])
        A = (gw0[0] * fx * inv_z, gw0[1] * fx * inv_z, gw0[2] * fx * inv_z)
        B = (gw1[0] * fy * inv_z, gw1[1] * fy * inv_z, gw1[2] * fy * inv_z)
        g_inv_z = (A[0] * (r00 - xr * r20) + A[1] * (r01 - xr * r21) + A[2] * (r02 - xr * r22)
                   + B[0] * (r10 - yr * r20) + B[1] * (r11 - yr * r21) + B[2] * (r12 - yr * r22)) * z_safe
        # the ratios x/z, y/z (gradient only inside their clamp) and u = fx x / z + cx, v = fy y / z + cy
        g_rx = -(A[0] * r20 + A[1] * r21 + A[2] * r22) if x_free else 0.0
        g_ry = -(B[0] * r20 + B[1] * r21 + B[2] * r22) if y_free else 0.0
        gu = g_means2d[g2] * fx if drawn else 0.0
        gv = g_means2d[g2 + _U1] * fy if drawn else 0.0
        g_px, g_py = (g_rx + gu) * inv_z, (g_ry + gv) * inv_z
        g_inv_z += (g_rx + gu) * px + (g_ry + gv) * py
        g_pz = (g_depths[g] if drawn else 0.0) - g_inv_z * inv_z * inv_z
        # p = R_cw m + t_cw
        out[k] = r00 * g_px + r10 * g_py + r20 * g_pz
        out[k + _U1] = r01 * g_px + r11 * g_py + r21 * g_pz
        out[k + _U2] = r02 * g_px + r12 * g_py + r22 * g_pz
        c0 += A[0] + g_px * mx
        c1 += A[1] + g_px * my
        c2 += A[2] + g_px * mz
        c3 += B[0] + g_py * mx
        c4 += B[1] + g_py * my
        c5 += B[2] + g_py * mz
        c6 += g_pz * mx - xr * A[0] - yr * B[0]
        c7 += g_pz * my - xr * A[1] - yr * B[1]
        c8 += g_pz * mz - xr * A[2] - yr * B[2]
        c9 += g_px
        c10 += g_py
        c11 += g_pz
    return c0, c1, c2, c3, c4, c5, c6, c7, c8, c9, c10, c11


@njit(parallel=True, cache=True)
def project_backward(means, scales, quats, cam, fx, fy, lims, radii, g_means2d, g_conics, g_depths):
    """Gradients of the drawn Gaussians (radii > 0; the others get none from the rasterizer) -> means (N, 3),
    scales (N, 3), quats (N, 4) (through the normalisation), and the camera's in parts to be summed (C, 12): R_cw
    row-major, t_cw."""
    n = means.shape[0]
    out = np.zeros((n, 10), means.dtype)
    gcam = np.zeros((_CHUNKS, 12))
    flat = (means.reshape(n * 3), scales.reshape(n * 3), quats.reshape(n * 4), radii, g_means2d.reshape(n * 2),
            g_conics.reshape(n * 3), g_depths)
    for chunk in prange(_CHUNKS):
        sums = _backward_range(chunk * n // _CHUNKS, (chunk + 1) * n // _CHUNKS, *flat, cam, fx, fy, lims,
                               out.reshape(n * 10))
        for j in range(12):
            gcam[chunk, j] = sums[j]
    return out[:, 0:3], out[:, 3:6], out[:, 6:10], gcam


class _ProjectCPU(torch.autograd.Function):
    """``project_forward`` / ``project_backward`` as an autograd function of means, scales, quats, R_cw, t_cw."""

    @staticmethod
    def forward(ctx, means, scales, quats, R_cw, t_cw, opacities, intrinsics, lims):
        arrays = [t.detach().contiguous().numpy() for t in (means, scales, quats)]
        cam = _camera(R_cw.detach().numpy(), t_cw.detach().numpy())
        fx, fy, cx, cy, width, height = intrinsics
        limits = alpha_limits(opacities.detach().numpy())  # the radius: where alpha reaches 1/255
        means2d, conics, depths, radii = project_forward(*arrays, limits, cam, fx, fy, cx, cy, width, height, lims)
        ctx.saved = (arrays, cam, fx, fy, lims, radii)
        radii_t = torch.from_numpy(radii)
        ctx.mark_non_differentiable(radii_t)
        return torch.from_numpy(means2d), torch.from_numpy(conics), torch.from_numpy(depths), radii_t

    @staticmethod
    def backward(ctx, g_means2d, g_conics, g_depths, _):
        arrays, cam, fx, fy, lims, radii = ctx.saved
        dtype = arrays[0].dtype
        grads = [t.contiguous().numpy().astype(dtype, copy=False) for t in (g_means2d, g_conics, g_depths)]
        gm, gs, gq, gcam = project_backward(*arrays, cam, fx, fy, lims, radii, *grads)
        g_cam = torch.from_numpy(gcam.sum(axis=0)).to(g_means2d.dtype)
        return (torch.from_numpy(gm), torch.from_numpy(gs), torch.from_numpy(gq), g_cam[:9].reshape(3, 3), g_cam[9:],
                None, None, None)


def project_cpu(gaussians: GaussianMap, fx: float, fy: float, cx: float, cy: float, width: int, height: int,
                T_world_cam: torch.Tensor, pose_delta: torch.Tensor | None = None) -> Projected:
    """``projection.project`` in numba: the same outputs and gradients (to the map and to ``pose_delta``)."""
    dtype = gaussians.means.dtype
    T_cw = camera_from_world(T_world_cam.to(dtype), pose_delta)
    lims = tuple(float(v) for v in view_clamp(fx, fy, cx, cy, width, height))
    # the kernels normalise the quaternions themselves (as gsplat's do): in torch, q / |q| and its backward took
    # ~6 ms at 200k Gaussians; an isotropic map's rotation is the identity (``GaussianMap.rotations``)
    quats = gaussians.rotations if gaussians.isotropic else gaussians.quats
    means2d, conics, depths, radii = _ProjectCPU.apply(
        gaussians.means, gaussians.scales, quats, T_cw[:3, :3], T_cw[:3, 3], gaussians.opacities,
        (float(fx), float(fy), float(cx), float(cy), int(width), int(height)), lims)
    return Projected(means2d, conics, depths, radii, radii > 0)
