"""Densification of the original 3DGS (Kerbl et al. 2023) for structure refinement: Gaussians whose screen-space
position gradient stays large are under-reconstructing; a small one is cloned (a copy the optimizer moves apart), a
large one split in two (samples of itself, scales / 1.6).

The statistic is the norm of the view-space gradient in normalised device coordinates (pixels x (W/2, H/2), as
gsplat's default strategy), averaged over the steps where the Gaussian was visible; "small" and "large" compare its
largest scale with ``percent_dense`` of the scene extent (the radius of the keyframe centers, x 1.1).
"""

from __future__ import annotations

import numpy as np
import torch

from onboard.splat.gaussians import GaussianMap
from onboard.splat.projection import quat_to_rotmat
from onboard.splat.render import RenderOutput

SPLIT_SHRINK = 1.6  # the original's 0.8 * N with N = 2 samples


def scene_extent(camera_centers: np.ndarray) -> float:
    """1.1 x the largest distance of the keyframe centers (K, 3) from their mean (1 m for a single keyframe)."""
    if len(camera_centers) < 2:
        return 1.0
    return 1.1 * float(np.linalg.norm(camera_centers - camera_centers.mean(axis=0), axis=1).max()) or 1.0


class GradientStats:
    """Accumulated view-space gradient norms (N,) and visible-step counts (N,) of the current Gaussians."""

    def __init__(self, n: int) -> None:
        self.sum = torch.zeros(n, dtype=torch.float64)
        self.count = torch.zeros(n, dtype=torch.int64)

    def add(self, out: RenderOutput, width: int, height: int) -> None:
        """After ``backward()`` of a loss on ``out``: add this step's gradient of its visible Gaussians."""
        if out.means2d.grad is None:
            return
        with torch.no_grad():
            g = out.means2d.grad.double() * torch.tensor([width / 2.0, height / 2.0], dtype=torch.float64)
            seen = out.visible & torch.isfinite(g).all(dim=1)
            self.sum[seen] += g[seen].norm(dim=1)
            self.count[seen] += 1

    def mean(self) -> torch.Tensor:
        return self.sum / self.count.clamp_min(1)


def densify(g: GaussianMap, optimizer: torch.optim.Optimizer, stats: GradientStats, threshold: float,
            extent: float, percent_dense: float, max_gaussians: int, generator: torch.Generator) -> tuple[int, int]:
    """Clone and split (see the module docstring) in place, keeping the optimizer's state in step; at most
    ``max_gaussians`` after (the largest gradients first). Returns (cloned, split)."""
    with torch.no_grad():
        grad = stats.mean()
        big = g.scales.max(dim=1).values > percent_dense * extent
        hot = grad >= threshold
        candidates = torch.nonzero(hot).flatten()
        room = max(0, max_gaussians - len(g))  # a clone or a split adds one Gaussian each
        if len(candidates) > room:
            candidates = candidates[torch.argsort(grad[candidates], descending=True)[:room]]
        chosen = torch.zeros(len(g), dtype=torch.bool)
        chosen[candidates] = True
        clone, split = chosen & ~big, chosen & big
        params = {name: p.detach() for name, p in g.parameters().items()}
        new = {name: torch.cat([p[clone], p[split], p[split]]) for name, p in params.items()}
        ids = torch.cat([g.keyframe_ids[clone], g.keyframe_ids[split], g.keyframe_ids[split]])
        n_split = int(split.sum())
        if n_split:
            scales = g.scales[split].repeat(2, 1)
            R = quat_to_rotmat(g.rotations[split]).repeat(2, 1, 1)
            offsets = torch.randn(2 * n_split, 3, generator=generator, dtype=scales.dtype) * scales
            first = int(clone.sum())
            new["means"][first:] += (R @ offsets[:, :, None])[:, :, 0]
            new["log_scales"][first:] = (scales / SPLIT_SHRINK).log()[:, :g.log_scales.shape[1]]
        g.add(GaussianMap(*(new[name] for name in ("means", "log_scales", "quats", "colors", "logit_opacities")),
                          ids), optimizer)
        if n_split:
            g.remove(torch.cat([split, torch.zeros(len(g) - len(split), dtype=torch.bool)]), optimizer)
        return int(clone.sum()), n_split
