"""Map maintenance between optimisation steps: pruning (the optimizer's moments follow the Gaussians)."""

from __future__ import annotations

from typing import Optional

import torch

from ..splat.gaussians import GaussianMap


def prune_mask(gaussians: GaussianMap, seed_log_scales: torch.Tensor, min_opacity: float,
               max_growth: float) -> torch.Tensor:
    """(N,) bool: Gaussians to remove: opacity under ``min_opacity``, or a scale more than ``max_growth`` times
    its seed scale (``seed_log_scales`` (N,))."""
    with torch.no_grad():
        faint = gaussians.opacities < min_opacity
        grown = gaussians.log_scales.max(dim=1).values > seed_log_scales + float(torch.log(torch.tensor(max_growth)))
        return faint | grown


def prune(gaussians: GaussianMap, seed_log_scales: torch.Tensor, min_opacity: float, max_growth: float,
          optimizer: Optional[torch.optim.Optimizer] = None) -> tuple[torch.Tensor, int]:
    """Remove what :func:`prune_mask` selects; returns the kept seed scales and how many were removed."""
    mask = prune_mask(gaussians, seed_log_scales, min_opacity, max_growth)
    removed = int(mask.sum())
    if removed:
        gaussians.remove(mask, optimizer)
    return seed_log_scales[~mask], removed
