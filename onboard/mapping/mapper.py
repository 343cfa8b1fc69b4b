"""Gaussian mapping (poses frozen): each new mapping keyframe seeds Gaussians where the map is empty, wrong or too
coarse for the view (replacing the coarse ones there: :mod:`.seeding`), then Adam optimises the Gaussians over a
window of keyframes, then faint and overgrown Gaussians are pruned.

Loss per view, as the released code: ``color_weight * ((1 - w) L1 + w (1 - SSIM))`` on color (w = ``ssim_weight``)
+ L1 of the rendered (alpha-weighted) depth where the stereo depth is valid. Iterations alternate between the
newest keyframe and a random other one of the window.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np
import torch

from ..config import MappingConfig
from ..splat.gaussians import GaussianMap
from ..splat.render import RenderOutput, render
from .losses import masked_l1, ssim
from .ops import drop_non_finite, prune, sanitize_gradients
from .seeding import coarse_gaussians, footprint_ratio, seed_gaussians
from .view import MappingView
from .window import select_window

log = logging.getLogger(__name__)


@dataclass
class MappingStep:
    """What one keyframe did to the map: Gaussians seeded / removed (pruned, or replaced by finer seeds) / in the map
    after, the window's size, the last loss, CPU seconds of seeding and optimisation and the optimisation iterations
    run."""

    seeded: int
    pruned: int
    gaussians: int
    window: int
    loss: float
    seed_s: float
    optimise_s: float
    iterations: int = 0


def view_loss(out: RenderOutput, view: MappingView, cfg: MappingConfig) -> torch.Tensor:
    """The mapping loss of one rendered view (see the module docstring)."""
    color = (1 - cfg.ssim_weight) * (out.color - view.image).abs().mean() + \
        cfg.ssim_weight * (1 - ssim(out.color, view.image))
    return cfg.color_weight * color + masked_l1(out.depth, view.depth, view.valid_depth)


class GaussianMapper:
    """The map of one flight and the mapping keyframes it was built from."""

    def __init__(self, cfg: MappingConfig, seed: int = 0, backend: str = "auto") -> None:
        self.cfg = cfg
        self.backend = backend
        self.rng = np.random.default_rng(seed)
        self.gaussians: Optional[GaussianMap] = None
        self.views: list[MappingView] = []
        self._seed_log_scales = torch.zeros(0)
        self._optimizer: Optional[torch.optim.Adam] = None

    def __len__(self) -> int:
        return 0 if self.gaussians is None else len(self.gaussians)

    def render(self, view: MappingView, T_world_cam: Optional[np.ndarray] = None, pose_delta=None) -> RenderOutput:
        """The map seen from ``T_world_cam`` (default: the view's pose) with the view's camera."""
        return render(self.gaussians, view.camera, view.T_world_cam if T_world_cam is None else T_world_cam,
                      pose_delta=pose_delta, backend=self.backend)

    def drop_non_finite(self) -> None:
        """Remove Gaussians with a NaN or infinite parameter (not expected, the gradients are sanitised; but a map
        must never stay poisoned: every render would refuse it)."""
        if len(self):
            before = len(self)
            self._seed_log_scales = drop_non_finite(self.gaussians, self._seed_log_scales, self._optimizer)
            if len(self) < before:
                log.warning("gaussian map: %d Gaussians with non-finite parameters removed", before - len(self))

    def add_keyframe(self, view: MappingView, stop: Optional[Callable[[], bool]] = None,
                     min_iterations: int = 1) -> MappingStep:
        """Seed from ``view`` (at its pose), optimise over its window, prune. stop: asked before each iteration once
        ``min_iterations`` have run (0: before the first; the view is then only seeded and joins the windows of the
        keyframes after it); True ends the optimisation there (the live time budget; None: ``cfg.iterations``, always:
        they are the most in any case)."""
        cfg = self.cfg
        t0 = time.perf_counter()
        self.drop_non_finite()
        rendered = ratio = None
        if len(self):
            with torch.no_grad():
                rendered = self.render(view)
            if cfg.seed_coarse_ratio > 0:
                ratio = footprint_ratio(self.gaussians, view, cfg, self.backend)
        new = seed_gaussians(view, rendered, cfg, ratio)
        replaced = 0
        if ratio is not None and len(new):
            coarse = coarse_gaussians(self.gaussians, view, rendered, ratio, cfg)
            replaced = int(coarse.sum())
            if replaced:
                self.gaussians.remove(coarse, self._optimizer)
                self._seed_log_scales = self._seed_log_scales[~coarse]
        if self.gaussians is None:
            self.gaussians = new
            self._optimizer = new.optimizer(self._learning_rates())
        elif len(new):
            self.gaussians.add(new, self._optimizer)
        self._seed_log_scales = torch.cat([self._seed_log_scales, new.log_scales.detach()[:, 0]])
        t1 = time.perf_counter()
        window = select_window(view, self.views, cfg.window_overlap, cfg.window_random, self.rng)
        self.views.append(view)
        loss, done = float("nan"), 0
        if len(self):
            while done < cfg.iterations and not (stop is not None and done >= min_iterations and stop()):
                target = window[0] if done % 2 == 0 or len(window) == 1 else \
                    window[1 + int(self.rng.integers(len(window) - 1))]
                self._optimizer.zero_grad(set_to_none=True)
                step_loss = view_loss(self.render(target), target, cfg)
                step_loss.backward()
                sanitize_gradients(self.gaussians)
                self._optimizer.step()
                self.drop_non_finite()
                loss = float(step_loss.detach())
                done += 1
            self._seed_log_scales, pruned = prune(self.gaussians, self._seed_log_scales, cfg.prune_opacity,
                                                  cfg.prune_scale_factor, self._optimizer)
        else:
            pruned = 0
        return MappingStep(len(new), pruned + replaced, len(self), len(window), loss, t1 - t0,
                           time.perf_counter() - t1, done)

    def _learning_rates(self) -> dict[str, float]:
        c = self.cfg
        return {"means": c.lr_means, "colors": c.lr_colors, "logit_opacities": c.lr_opacity, "log_scales": c.lr_scales}
