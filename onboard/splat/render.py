"""The one public render entry: Gaussians + camera -> color, depth, silhouette, and what densification needs.

``render(gaussians, camera, T_world_cam)`` (camera: ``onboard.geometry.camera.PinholeIntrinsics``) projects and
rasterizes with the backend: ``cpu`` (numba with hand-written backwards: the projection in
``cpu_projection.py``, the tile kernel in ``cpu_kernel.py``), ``reference`` (pure torch: ``projection.py``
and ``reference.py``, the test oracle) or ``cuda`` (gsplat's ``rasterization``, imported only
when torch sees a CUDA device, never on a CPU machine, where gsplat would try to JIT-build).
Gradients flow to every Gaussian attribute and to ``pose_delta``, a (6,) = (rho, phi) tangent
perturbation of the camera: the camera is ``T_world_cam @ exp(pose_delta)``, so that tracking
optimises the pose alone.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numba
import numpy as np
import torch

from . import cpu_kernel
from ..geometry.camera import PinholeIntrinsics
from .cpu_projection import project_cpu
from .cpu_sort import depth_order
from .gaussians import GaussianMap
from .projection import Projected, project
from .reference import rasterize_reference


@dataclass
class RenderOutput:
    """color (H, W, 3); depth (H, W), alpha-weighted camera z (divide by silhouette for the expected
    depth of covered pixels); silhouette (H, W) = accumulated opacity 1 - prod(1 - alpha), the paper's
    S(p); means2d (N, 2) screen positions with ``retain_grad()`` (after ``backward()``, the norm of
    their ``.grad`` is the densification statistic); radii (N,) px; visible (N,) bool."""

    color: torch.Tensor
    depth: torch.Tensor
    silhouette: torch.Tensor
    means2d: torch.Tensor
    radii: torch.Tensor
    visible: torch.Tensor


class _RasterizeCPU(torch.autograd.Function):
    """The numba kernel as an autograd function over screen-space Gaussians."""

    @staticmethod
    def forward(ctx, means2d, conics, colors, opacities, depths, radii, background, width, height):
        arrays = [t.detach().contiguous().numpy() for t in (means2d, conics, colors, opacities, depths)]
        radii_np = radii.numpy()
        order = depth_order(arrays[4])
        arrays.append(cpu_kernel.alpha_limits(arrays[3]))
        offsets, pairs = cpu_kernel.bin_gaussians(arrays[0], arrays[1], arrays[5], radii_np, order, width, height,
                                                  numba.get_num_threads())
        most = int(np.diff(offsets).max(initial=0))  # the longest tile list
        if arrays[0].dtype == np.float32 and most >= cpu_kernel.MAX_TILE_PAIRS_FLOAT32:
            raise ValueError(f"a tile lists {most} Gaussians; the float32 kernels take at most "
                             f"{cpu_kernel.MAX_TILE_PAIRS_FLOAT32 - 1} (render the map in float64)")
        bg = background.detach().numpy().astype(arrays[0].dtype)
        color, depth, final_t, stop = cpu_kernel.rasterize_forward(*arrays, offsets, pairs, width, height, bg,
                                                                   numba.get_num_threads())
        ctx.saved = (arrays, offsets, pairs, bg, final_t, stop, width, height)
        silhouette = 1 - final_t
        return torch.from_numpy(color), torch.from_numpy(depth), torch.from_numpy(silhouette)

    @staticmethod
    def backward(ctx, grad_color, grad_depth, grad_silhouette):
        arrays, offsets, pairs, bg, final_t, stop, width, height = ctx.saved
        dtype = arrays[0].dtype
        grads = [g.contiguous().numpy().astype(dtype, copy=False) for g in (grad_color, grad_depth, grad_silhouette)]
        color_grads = ctx.needs_input_grad[2]  # pose-only tracking: the colors need none
        backward = cpu_kernel.rasterize_backward if color_grads else cpu_kernel.rasterize_backward_without_colors
        per_pair = backward(*arrays, offsets, pairs, width, height, bg, final_t, stop, *grads, numba.get_num_threads())
        per_gaussian = [torch.from_numpy(g) for g in
                        cpu_kernel.reduce_pairs(per_pair, pairs, arrays[0].shape[0], numba.get_num_threads())]
        if not color_grads:
            per_gaussian[2] = None
        return *per_gaussian, None, None, None, None


def _rasterize_cuda(gaussians: GaussianMap, camera: PinholeIntrinsics, T_world_cam, pose_delta, background):
    """gsplat on CUDA (unverified on this project's machines: none has a GPU)."""
    from gsplat import rasterization  # imported here only: a CPU machine never loads gsplat

    from .projection import camera_from_world

    viewmat = camera_from_world(T_world_cam, pose_delta)[None]
    K = torch.tensor([[camera.fx, 0, camera.cx], [0, camera.fy, camera.cy], [0, 0, 1]], dtype=viewmat.dtype,
                     device=viewmat.device)[None]
    colors, alphas, meta = rasterization(gaussians.means, gaussians.rotations, gaussians.scales,
                                         gaussians.opacities, gaussians.colors, viewmat, K, camera.width,
                                         camera.height, render_mode="RGB+ED", backgrounds=background[None],
                                         packed=False)
    silhouette = alphas[0, ..., 0]
    means2d = meta["means2d"]
    means2d.retain_grad()
    return RenderOutput(colors[0, ..., :3], colors[0, ..., 3] * silhouette, silhouette, means2d[0],
                        meta["radii"][0], meta["radii"][0] > 0)


def render(gaussians: GaussianMap, camera: PinholeIntrinsics, T_world_cam, pose_delta: Optional[torch.Tensor] = None,
           background=(0.0, 0.0, 0.0), backend: str = "auto", threads: int = 0) -> RenderOutput:
    """Render ``gaussians`` seen from ``T_world_cam @ exp(pose_delta)`` (T_world_cam (4, 4), OpenCV axes).

    backend: ``auto`` (cuda when the map is on a CUDA device, else cpu), ``cpu``, ``reference``, ``cuda``.
    threads: numba threads for ``cpu`` (0 = all). An empty map, or a camera that sees no Gaussian,
    renders the background with zero depth and silhouette. NaN or infinite attributes raise.
    """
    gaussians.check_finite()
    dtype = gaussians.means.dtype
    T = torch.as_tensor(T_world_cam, dtype=dtype)
    if T.shape != (4, 4) or not torch.isfinite(T).all():
        raise ValueError("T_world_cam must be a finite (4, 4) pose")
    bg = torch.as_tensor(background, dtype=dtype).reshape(3)
    if backend == "auto":
        backend = "cuda" if gaussians.means.is_cuda else "cpu"
    if backend == "cuda":
        if not torch.cuda.is_available():
            raise ValueError("backend 'cuda' needs a CUDA device (torch.cuda.is_available() is False)")
        return _rasterize_cuda(gaussians, camera, T, pose_delta, bg.to(gaussians.means.device))
    if backend not in ("cpu", "reference"):
        raise ValueError(f"unknown backend {backend!r}; expected auto, cpu, reference or cuda")
    project_on = project if backend == "reference" else project_cpu
    proj: Projected = project_on(gaussians, camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height,
                                 T, pose_delta)
    means2d = proj.means2d
    if means2d.requires_grad:
        means2d.retain_grad()
    args = (means2d, proj.conics, gaussians.colors, gaussians.opacities, proj.depths, proj.radii)
    if backend == "reference":
        color, depth, silhouette = rasterize_reference(*args, camera.width, camera.height, bg)
    else:
        if threads:
            cpu_kernel.set_threads(threads)
        color, depth, silhouette = _RasterizeCPU.apply(*args, bg, camera.width, camera.height)
    return RenderOutput(color, depth, silhouette, means2d, proj.radii, proj.visible)


def render_values(gaussians: GaussianMap, values: torch.Tensor, camera: PinholeIntrinsics, T_world_cam,
                  backend: str = "auto") -> RenderOutput:
    """The map seen from ``T_world_cam`` (4, 4) with each Gaussian's color set to its entry of ``values`` (N,) in every
    channel, without gradients: ``color[..., 0]`` (h, w) is the alpha-weighted sum of the values over each pixel's
    Gaussians, beside its ``silhouette`` (a per-Gaussian quantity as an image: a flag, a size)."""
    params = {name: p.detach() for name, p in gaussians.parameters().items()}
    params["colors"] = values.to(gaussians.means.dtype).reshape(-1, 1).expand(-1, 3).contiguous()
    with torch.no_grad():
        return render(GaussianMap(**params, keyframe_ids=gaussians.keyframe_ids), camera, T_world_cam,
                      backend=backend)
