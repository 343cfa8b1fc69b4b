"""A mapping keyframe's pose against the frozen Gaussian map (paper eq. 4-7).

Adam on a (6,) tangent perturbation of the starting pose (the renderer's ``pose_delta``: the camera is
``T_start @ exp(delta)``), rotation and translation at their own learning rates, the map frozen:

- ``L_render = lambda_color * L1(color) + lambda_depth * L1(depth)`` over the pixels whose rendered silhouette is
  over ``silhouette_threshold`` (depth where the stereo depth is valid, too);
- ``L_warp = L_FP + gamma * L_FM`` over the LightGlue matches to the previous mapping keyframe: its keypoints lifted
  with their own stereo depth (``warp_lift: rendered``, the paper's: with the map's rendered depth at its pose),
  projected into the current pose; L_FP the mean pixel distance (render scale) to their matches, L_FM the mean L1
  difference of the current keyframe's descriptor map at the projected point and the previous keypoint's
  descriptor; keypoints farther than ``max_keypoint_depth_m`` masked out, and with the rendered lift those whose
  rendered depth disagrees with the previous keyframe's stereo depth by more than ``warp_depth_agreement``;
- ``L = L_render + alpha * L_warp``.

Up to ``iterations`` steps, stopped early after ``patience`` steps without a 0.1 % lower loss; the lowest-loss pose is
kept. The result is rejected (the start pose stands) when the map covers too little of the view to track against
(under ``min_coverage`` of the pixels, and no warp terms), or when the pose moved farther than ``max_jump_m`` /
``max_jump_deg`` from its start.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np
import torch

from ..config import TrackingConfig
from ..frontend.features import DescriptorMap
from ..geometry.camera import PinholeIntrinsics
from ..geometry.se3 import orthonormalize, rotation_angle_deg, transform_points
from ..mapping.losses import masked_l1
from ..mapping.view import MappingView
from ..splat.gaussians import GaussianMap
from ..splat.projection import se3_exp
from ..splat.render import RenderOutput, render

IMPROVEMENT = 1e-3  # a step counts as progress when it lowers the best loss by this fraction
MIN_STEPS = 2  # steps run however early ``stop`` says so


@dataclass
class WarpTerms:
    """The previous mapping keyframe's matched keypoints: points_world (M, 3) (lifted with the rendered depth),
    uv_match (M, 2) their matches in the current keyframe, render-scale pixels, desc_prev (M, D) their descriptors;
    descriptor_map: the current keyframe's dense map (full-resolution pixel coordinates); pixel_scale: render-scale
    pixels per full-resolution pixel."""

    points_world: torch.Tensor
    uv_match: torch.Tensor
    desc_prev: torch.Tensor
    descriptor_map: Optional[DescriptorMap]
    pixel_scale: float

    def __len__(self) -> int:
        return len(self.points_world)


@dataclass
class TrackingResult:
    """T_world_cam (4, 4): the tracked pose (the start pose when rejected); accepted; reason: why rejected ('' when
    accepted); loss_start / loss_best; iterations run; coverage: share of pixels under the silhouette mask at the
    start; seconds of CPU time."""

    T_world_cam: np.ndarray
    accepted: bool
    reason: str
    loss_start: float
    loss_best: float
    iterations: int
    coverage: float
    seconds: float


def warp_terms(rendered_prev: Optional[RenderOutput], T_world_prev: np.ndarray, keypoints_prev: np.ndarray,
               desc_prev: np.ndarray, keypoints_cur: np.ndarray, descriptor_map: Optional[DescriptorMap],
               camera: PinholeIntrinsics, pixel_scale: float, cfg: TrackingConfig,
               dtype: torch.dtype = torch.float32, stereo_depth_prev: Optional[np.ndarray] = None,
               stereo_points_prev: Optional[np.ndarray] = None) -> Optional[WarpTerms]:
    """The warp terms of M matched keypoints: keypoints_prev (M, 2) full-resolution pixels of the previous view, lifted
    with its rendered depth (``rendered_prev``, at ``camera`` = render scale, from ``T_world_prev``), desc_prev (M, D)
    their descriptors, keypoints_cur (M, 2) their matches in the current view (full resolution); matches under the
    silhouette threshold, without rendered depth, farther than ``max_keypoint_depth_m`` or, where
    ``stereo_depth_prev`` (h, w) of the previous view (render scale, 0: invalid) is valid, off it by more than
    ``warp_depth_agreement`` of it are dropped (None: none left). stereo_points_prev (M, 3): the keypoints' own
    stereo points in the previous camera frame (``tracking.warp_lift: stereo``): lifted with those instead (no render
    needed), and only the depth bound applies."""
    if stereo_points_prev is not None:
        cam = np.asarray(stereo_points_prev, np.float64)
        keep = (cam[:, 2] > 0) & (cam[:, 2] < cfg.max_keypoint_depth_m)
        if not keep.any():
            return None
        return _terms(transform_points(T_world_prev, cam[keep]), keypoints_cur, desc_prev, keep, descriptor_map,
                      pixel_scale, dtype)
    uv_prev = (np.asarray(keypoints_prev, np.float64) + 0.5) * pixel_scale - 0.5
    u = np.clip(np.rint(uv_prev[:, 0]).astype(int), 0, camera.width - 1)
    v = np.clip(np.rint(uv_prev[:, 1]).astype(int), 0, camera.height - 1)
    sil = rendered_prev.silhouette.detach().numpy()[v, u]
    depth = rendered_prev.depth.detach().numpy()[v, u] / np.maximum(sil, 1e-6)
    keep = (sil > cfg.silhouette_threshold) & (depth > 0) & (depth < cfg.max_keypoint_depth_m)
    if stereo_depth_prev is not None and cfg.warp_depth_agreement > 0:
        stereo = np.asarray(stereo_depth_prev)[v, u]
        keep &= (stereo <= 0) | (np.abs(depth - stereo) <= cfg.warp_depth_agreement * stereo)
    if not keep.any():
        return None
    points = transform_points(T_world_prev, camera.unproject(uv_prev[keep], depth[keep]))
    return _terms(points, keypoints_cur, desc_prev, keep, descriptor_map, pixel_scale, dtype)


def _terms(points_world: np.ndarray, keypoints_cur: np.ndarray, desc_prev: np.ndarray, keep: np.ndarray,
           descriptor_map: Optional[DescriptorMap], pixel_scale: float, dtype: torch.dtype) -> WarpTerms:
    """The warp terms of the ``keep`` matches, their previous keypoints lifted to points_world (K, 3)."""
    uv_cur = (np.asarray(keypoints_cur, np.float64)[keep] + 0.5) * pixel_scale - 0.5
    return WarpTerms(torch.as_tensor(points_world, dtype=dtype), torch.as_tensor(uv_cur, dtype=dtype),
                     torch.as_tensor(np.asarray(desc_prev)[keep], dtype=dtype), descriptor_map, pixel_scale)


def _pose(T_start: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    return T_start @ se3_exp(delta)


def warp_loss(terms: WarpTerms, T_world_cam: torch.Tensor, view: MappingView, gamma: float) -> torch.Tensor:
    """L_FP + gamma * L_FM of ``terms`` seen from ``T_world_cam`` (differentiable w.r.t. it)."""
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    p = (terms.points_world - t) @ R  # camera frame: R^T (X - t), row-wise
    z = p[:, 2].clamp_min(1e-3)
    cam = view.camera
    uv = torch.stack([cam.fx * p[:, 0] / z + cam.cx, cam.fy * p[:, 1] / z + cam.cy], dim=1)
    loss = (uv - terms.uv_match).norm(dim=1).mean()
    if gamma > 0 and terms.descriptor_map is not None:
        full = (uv + 0.5) / terms.pixel_scale - 0.5  # full-resolution pixels of the descriptor map
        desc = terms.descriptor_map.sample_torch(full.to(torch.float32)).to(uv.dtype)
        loss = loss + gamma * (desc - terms.desc_prev).abs().mean()
    return loss


def track(gaussians: GaussianMap, view: MappingView, T_start: np.ndarray, warp: Optional[WarpTerms],
          cfg: TrackingConfig, backend: str = "auto", stop: Optional[Callable[[], bool]] = None) -> TrackingResult:
    """Optimise the pose of ``view`` (its image and stereo depth) from ``T_start`` against ``gaussians``. stop: asked
    after each step from the ``MIN_STEPS``-th on; True ends tracking there (the live time budget; None: never)."""
    t0 = time.perf_counter()
    dtype = gaussians.means.dtype
    T0 = torch.as_tensor(T_start, dtype=dtype)
    use_render = cfg.render_loss and len(gaussians) > 0
    use_warp = cfg.warp_loss and warp is not None and len(warp) > 0
    # the map's tensors without their autograd history (shared, not copied): no gradient work for the map
    frozen = GaussianMap(*(p.detach() for p in gaussians.parameters().values()), gaussians.keyframe_ids)
    rho = torch.zeros(3, dtype=dtype, requires_grad=True)
    phi = torch.zeros(3, dtype=dtype, requires_grad=True)
    optimizer = torch.optim.Adam([{"params": [rho], "lr": cfg.lr_translation}, {"params": [phi], "lr": cfg.lr_rotation}])
    valid = view.valid_depth
    best = (float("inf"), np.zeros(6))
    start_loss, coverage, since_best, iterations = float("nan"), 0.0, 0, 0
    for iterations in range(1, cfg.iterations + 1):
        optimizer.zero_grad(set_to_none=True)
        delta = torch.cat([rho, phi])
        loss = delta.sum() * 0.0
        if use_render:
            out = render(frozen, view.camera, T0, pose_delta=delta, backend=backend)
            mask = out.silhouette.detach() > cfg.silhouette_threshold
            if iterations == 1:
                coverage = float(mask.float().mean())
                if coverage < cfg.min_coverage and not use_warp:
                    break
            loss = loss + cfg.lambda_color * masked_l1(out.color, view.image, mask) + \
                cfg.lambda_depth * masked_l1(out.depth, view.depth, mask & valid)
        if use_warp:
            loss = loss + cfg.alpha * warp_loss(warp, _pose(T0, delta), view, cfg.gamma)
        value = float(loss.detach())
        if iterations == 1:
            start_loss = value
        if value < best[0] * (1 - IMPROVEMENT) or iterations == 1:
            best, since_best = (value, delta.detach().numpy().copy()), 0
        else:
            since_best += 1
            if value < best[0]:
                best = (value, delta.detach().numpy().copy())
            if since_best >= cfg.patience:
                break
        loss.backward()
        optimizer.step()
        if stop is not None and iterations >= MIN_STEPS and stop():
            break
    seconds = time.perf_counter() - t0
    if not (use_render or use_warp) or (use_render and not use_warp and coverage < cfg.min_coverage):
        return TrackingResult(np.asarray(T_start, np.float64).copy(), False, "map does not cover the view",
                              start_loss, start_loss, iterations, coverage, seconds)
    with torch.no_grad():
        T = _pose(T0, torch.as_tensor(best[1], dtype=dtype)).numpy().astype(np.float64)
    T[:3, :3] = orthonormalize(T[:3, :3])  # made in float32: corrections chained over a flight must stay rotations
    step = np.linalg.inv(T_start) @ T
    if np.linalg.norm(step[:3, 3]) > cfg.max_jump_m or rotation_angle_deg(step[:3, :3]) > cfg.max_jump_deg:
        return TrackingResult(np.asarray(T_start, np.float64).copy(), False, "jump", start_loss, best[0], iterations,
                              coverage, seconds)
    return TrackingResult(T, True, "", start_loss, best[0], iterations, coverage, seconds)
