"""Structure refinement of one submap (the paper's): after the Gaussian adjustment every isotropic Gaussian becomes an
ellipsoid (its radius -> three equal scales, identity rotation: the same image), then all attributes are optimised
against the submap's keyframe images, poses frozen, one random keyframe per step:

    L = (1 - w) L1 + w (1 - SSIM) + lambda_s * mean_i min(s_i1, s_i2, s_i3)

(the scale term after ``refine.scale_warmup`` steps; scales in meters). Culling as the original 3DGS: Gaussians under
``refine.prune_opacity`` are removed every ``refine.prune_every`` steps; densification (``refine.densify``) clones and
splits as the original 3DGS (:mod:`offboard.refine.densification`), up to ``refine.densify_max_factor`` times the
Gaussians the submap came with. Before the first step, spheres at the keypoints' stereo points cover what each
keyframe's render leaves uncovered near it (the keyframes the live mapping had no time for seeded nothing;
``refine.keypoint_seeds``, :mod:`offboard.refine.keypoint_seeds`), then far-field spheres what is still uncovered
(``refine.far_field``, :mod:`offboard.refine.far_field`); the scale term leaves the far field out.

After every step each Gaussian's scales are capped at ``refine.max_scale_path_ratio`` times its distance from the
path the keyframes were flown along (the polyline through their centres). Fitted to views a few meters apart, a
Gaussian near the path (the road under the camera, say) can grow large at no cost in any keyframe that sees it, yet
fill the view of a camera between two keyframes: on the urban benchmark flight such views rendered as one grey blob
(10-12 dB). The cap bounds how large a Gaussian can look from anywhere on the path.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import cv2
import numpy as np
import torch

from onboard.config import RefineConfig
from onboard.geometry.camera import PinholeIntrinsics
from onboard.mapping.losses import ssim
from onboard.mapping.ops import drop_non_finite, sanitize_gradients
from onboard.splat.gaussians import GaussianMap
from onboard.splat.render import render
from onboard.submap.format import Submap, decode_image

from .densification import GradientStats, densify, scene_extent
from .far_field import far_field_gaussians, near_field
from .keypoint_seeds import keypoint_gaussians


@dataclass
class TrainingView:
    """A keyframe image as refinement fits it: keyframe_id; camera (render-scale intrinsics); image (h, w, 3) float32
    in [0, 1]; T_world_cam (4, 4), the optimised pose (OpenCV axes); points_cam (N, 3) m, its keypoints lifted with
    stereo depth, camera frame (may be empty)."""

    keyframe_id: int
    camera: PinholeIntrinsics
    image: torch.Tensor
    T_world_cam: np.ndarray
    points_cam: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))


@dataclass
class RefineStats:
    """What refinement did to one submap: Gaussians before / after, added from keypoints, in the far field and by
    densification, steps, the mean loss of the first and the last 50 steps, seconds of optimisation, keyframe images fitted."""

    gaussians_before: int
    gaussians_after: int
    keypoint_seeds: int
    far_field: int
    densified: int
    iterations: int
    loss_first: float
    loss_last: float
    seconds: float
    views: int

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def resize_rgb(image: np.ndarray, camera: PinholeIntrinsics) -> torch.Tensor:
    """A uint8 RGB or gray image resized (INTER_AREA) to ``camera``'s size: (h, w, 3) float32 in [0, 1]."""
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    image = cv2.resize(image, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
    return torch.from_numpy(image.astype(np.float32) / 255.0)


def training_views(submap: Submap, intrinsics: PinholeIntrinsics, scale: float) -> list[TrainingView]:
    """The submap's keyframes that kept an image, at ``scale`` of ``intrinsics``, at the poses of its database, with
    their keypoints' stereo points."""
    camera = intrinsics.scaled(scale)
    db = submap.keyframes
    views = []
    for row, k in enumerate(db.ids.tolist()):
        data = submap.images.get(int(k))
        image = decode_image(data) if data else None
        if image is not None:
            points = db.points_cam[db.offsets[row]:db.offsets[row + 1]]
            views.append(TrainingView(int(k), camera, resize_rgb(image, camera), db.T_world_cam[row].copy(), points))
    return views


def to_ellipsoids(gaussians: GaussianMap) -> GaussianMap:
    """A new anisotropic map: each sphere's radius as three equal scales, identity rotations (renders the same)."""
    if not gaussians.isotropic:
        return gaussians.select(torch.ones(len(gaussians), dtype=torch.bool))
    n = len(gaussians)
    quats = torch.zeros(n, 4, dtype=gaussians.means.dtype)
    quats[:, 0] = 1.0
    params = [gaussians.means.detach().clone(), gaussians.log_scales.detach().expand(n, 3).clone(), quats,
              gaussians.colors.detach().clone(), gaussians.logit_opacities.detach().clone()]
    return GaussianMap(*[p.contiguous().requires_grad_(True) for p in params], gaussians.keyframe_ids.clone())


def refinement_loss(color: torch.Tensor, image: torch.Tensor, gaussians: GaussianMap, cfg: RefineConfig,
                    step: int, regularised: Optional[torch.Tensor] = None) -> torch.Tensor:
    """The module docstring's loss of one rendered ``color`` (h, w, 3) against ``image`` at step ``step``; the scale
    term over the ``regularised`` Gaussians ((N,) bool; default all)."""
    loss = (1 - cfg.ssim_weight) * (color - image).abs().mean() + cfg.ssim_weight * (1 - ssim(color, image))
    if cfg.scale_weight > 0 and step >= cfg.scale_warmup and not gaussians.isotropic and len(gaussians):
        smallest = gaussians.log_scales.exp().min(dim=1).values
        if regularised is not None:
            smallest = smallest[regularised]
        if len(smallest):
            loss = loss + cfg.scale_weight * smallest.mean()
    return loss


def distance_to_path(points: torch.Tensor, path: torch.Tensor) -> torch.Tensor:
    """(N,) distance of each of ``points`` (N, 3) to the polyline through ``path`` (K, 3) (one point: to it).

    Per segment a -> b, with t the clamped projection of p onto it: |p - a|^2 - 2 t (p - a).(b - a) + t^2 |b - a|^2,
    from (N, K) products (in float64, about the path's mean: no (N, K, 3) temporaries; 20k points, 36 keyframes: a
    few ms)."""
    dtype = points.dtype
    centre = path.to(torch.float64).mean(dim=0)
    p, path = points.to(torch.float64) - centre, path.to(torch.float64) - centre
    if len(path) == 1:
        return (p - path[0]).norm(dim=1).to(dtype)
    a, ab = path[:-1], path[1:] - path[:-1]
    ab2 = (ab * ab).sum(dim=1)
    pa2 = (p * p).sum(dim=1, keepdim=True) - 2 * p @ a.T + (a * a).sum(dim=1)[None]
    pa_ab = p @ ab.T - (a * ab).sum(dim=1)[None]
    t = (pa_ab / ab2.clamp_min(1e-12)[None]).clamp(0, 1)
    d2 = pa2 - 2 * t * pa_ab + t * t * ab2[None]
    return d2.min(dim=1).values.clamp_min(0).sqrt().to(dtype)


def cap_scales(gaussians: GaussianMap, path: torch.Tensor, ratio: float) -> None:
    """Clamp every Gaussian's scales to ``ratio`` times its distance from the polyline ``path`` (K, 3), in place."""
    with torch.no_grad():
        d = distance_to_path(gaussians.means.detach(), path.to(gaussians.means.dtype))
        cap = torch.log((ratio * d).clamp_min(1e-6))
        gaussians.log_scales.copy_(torch.minimum(gaussians.log_scales, cap[:, None]))


def refine_gaussians(gaussians: GaussianMap, views: list[TrainingView], cfg: RefineConfig, seed: int = 0,
                     backend: str = "auto", progress: Optional[Callable[[int, float], None]] = None
                     ) -> tuple[GaussianMap, RefineStats]:
    """Refine a copy of ``gaussians`` (isotropic or not) against ``views``; ``cfg.anisotropic`` False keeps spheres.
    Deterministic for a seed and a thread count. progress(step, mean loss of the last 100 steps) every 100 steps."""
    if not views:
        raise ValueError("refinement needs at least one keyframe image")
    g = to_ellipsoids(gaussians) if cfg.anisotropic else gaussians.select(torch.ones(len(gaussians), dtype=torch.bool))
    before = len(g)
    from_keypoints = keypoint_gaussians(g, views, cfg) if cfg.keypoint_seeds else None
    if from_keypoints is not None:
        g.add(from_keypoints)
    far = far_field_gaussians(g, views, cfg) if cfg.far_field else None
    if far is not None:
        g.add(far)
    centres = torch.as_tensor(np.stack([v.T_world_cam[:3, 3] for v in sorted(views, key=lambda v: v.keyframe_id)]))
    lr = {"means": cfg.lr_means, "log_scales": cfg.lr_scales, "colors": cfg.lr_colors,
          "logit_opacities": cfg.lr_opacity, "quats": 0.0 if g.isotropic else cfg.lr_quats}
    optimizer = g.optimizer(lr)
    rng = np.random.default_rng(seed)
    generator = torch.Generator().manual_seed(seed)
    extent = scene_extent(np.stack([v.T_world_cam[:3, 3] for v in views]))
    stats = GradientStats(len(g))
    densify_until = int(cfg.densify_until * cfg.iterations)
    cap = int(cfg.densify_max_factor * before)
    added = 0
    losses: list[float] = []
    t0 = time.perf_counter()
    for step in range(cfg.iterations):
        view = views[int(rng.integers(len(views)))]
        out = render(g, view.camera, view.T_world_cam, backend=backend)
        scale_term = cfg.far_field and cfg.scale_weight > 0 and step >= cfg.scale_warmup and not g.isotropic
        regularised = near_field(g, centres, cfg) if scale_term else None
        loss = refinement_loss(out.color, view.image, g, cfg, step, regularised)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        sanitize_gradients(g)
        if cfg.densify and step < densify_until:
            if len(stats.sum) != len(g):  # Gaussians were culled since the statistic started
                stats = GradientStats(len(g))
            stats.add(out, view.camera.width, view.camera.height)
        optimizer.step()
        losses.append(float(loss.detach()))
        with torch.no_grad():
            g.colors.clamp_(0.0, 1.0)
        if cfg.max_scale_path_ratio > 0:
            cap_scales(g, centres, cfg.max_scale_path_ratio)
        if cfg.densify and cfg.densify_from <= step + 1 < densify_until and (step + 1) % cfg.densify_every == 0:
            cloned, split = densify(g, optimizer, stats, cfg.densify_grad, extent, cfg.percent_dense, cap, generator)
            added += cloned + split
            stats = GradientStats(len(g))
        if cfg.prune_every and (step + 1) % cfg.prune_every == 0 and step + 1 < cfg.iterations:
            faint = g.opacities.detach() < cfg.prune_opacity
            if faint.any():
                g.remove(faint, optimizer)
        if len(g):
            drop_non_finite(g, torch.zeros(len(g)), optimizer)
        if progress is not None and (step + 1) % 100 == 0:
            progress(step + 1, float(np.mean(losses[-100:])))
    result = RefineStats(before, len(g), 0 if from_keypoints is None else len(from_keypoints),
                         0 if far is None else len(far), added, cfg.iterations,
                         float(np.mean(losses[:50])), float(np.mean(losses[-50:])), time.perf_counter() - t0, len(views))
    return g.select(torch.ones(len(g), dtype=torch.bool)), result
