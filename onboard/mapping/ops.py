"""Map maintenance between optimisation steps: pruning (the optimizer's moments follow the Gaussians), and keeping
non-finite values out of the map."""

from __future__ import annotations

from typing import Optional

import torch

from ..splat.gaussians import GaussianMap


def non_finite_mask(gaussians: GaussianMap) -> torch.Tensor:
    """(N,) bool: Gaussians with a NaN or infinite parameter."""
    with torch.no_grad():
        bad = torch.zeros(len(gaussians), dtype=torch.bool)
        for p in gaussians.parameters().values():
            bad |= ~torch.isfinite(p.reshape(len(gaussians), -1)).all(dim=1)
        return bad


def prune_mask(gaussians: GaussianMap, seed_log_scales: torch.Tensor, min_opacity: float,
               max_growth: float) -> torch.Tensor:
    """(N,) bool: Gaussians to remove: opacity under ``min_opacity``, a scale more than ``max_growth`` times
    its seed scale (``seed_log_scales`` (N,)), or a non-finite parameter."""
    with torch.no_grad():
        faint = gaussians.opacities < min_opacity
        grown = gaussians.log_scales.max(dim=1).values > seed_log_scales + float(torch.log(torch.tensor(max_growth)))
        return faint | grown | non_finite_mask(gaussians)


def drop_non_finite(gaussians: GaussianMap, seed_log_scales: torch.Tensor,
                    optimizer: Optional[torch.optim.Optimizer] = None) -> torch.Tensor:
    """Remove Gaussians with a non-finite parameter (one reduction per parameter when there is none); returns the
    kept seed scales."""
    with torch.no_grad():
        if all(torch.isfinite(p.sum()) for p in gaussians.parameters().values()):
            return seed_log_scales
    bad = non_finite_mask(gaussians)
    if bad.any():
        gaussians.remove(bad, optimizer)
    return seed_log_scales[~bad]


def sanitize_gradients(gaussians: GaussianMap) -> None:
    """Zero NaN / infinite gradient entries (a degenerate projection, e.g. a Gaussian at the camera center) so that
    one bad Gaussian cannot poison the map through the optimizer step."""
    for p in gaussians.parameters().values():
        if p.grad is not None:
            torch.nan_to_num_(p.grad, nan=0.0, posinf=0.0, neginf=0.0)


def prune(gaussians: GaussianMap, seed_log_scales: torch.Tensor, min_opacity: float, max_growth: float,
          optimizer: Optional[torch.optim.Optimizer] = None) -> tuple[torch.Tensor, int]:
    """Remove what :func:`prune_mask` selects; returns the kept seed scales and how many were removed."""
    mask = prune_mask(gaussians, seed_log_scales, min_opacity, max_growth)
    removed = int(mask.sum())
    if removed:
        gaussians.remove(mask, optimizer)
    return seed_log_scales[~mask], removed
