"""The Gaussian map: raw (optimised) parameters, their activations in one place, and add / remove /
select that keep an Adam optimizer's state consistent (what densification and culling need).

Raw parameters (torch tensors, float32 by default, ``requires_grad``), N Gaussians:

- ``means`` (N, 3): centers in the world frame, meters;
- ``log_scales`` (N, 1) isotropic or (N, 3) anisotropic: log of the standard deviations, meters;
- ``quats`` (N, 4): rotation (w, x, y, z), unnormalised (ignored by isotropic maps);
- ``colors`` (N, 3): RGB in [0, 1] (no activation; clamp when you need to);
- ``logit_opacities`` (N,): logit of the opacity;
- ``keyframe_ids`` (N,) int64, not optimised: the keyframe that created each Gaussian.

Activations as the original 3DGS: ``scales = exp(log_scales)``, ``opacities = sigmoid(logit)``,
``rotations = quats / |quats|``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch

PARAMETERS = ("means", "log_scales", "quats", "colors", "logit_opacities")


@dataclass
class GaussianMap:
    means: torch.Tensor
    log_scales: torch.Tensor
    quats: torch.Tensor
    colors: torch.Tensor
    logit_opacities: torch.Tensor
    keyframe_ids: torch.Tensor

    def __post_init__(self) -> None:
        n = self.means.shape[0]
        shapes = {"means": (n, 3), "quats": (n, 4), "colors": (n, 3), "logit_opacities": (n,),
                  "keyframe_ids": (n,)}
        for name, shape in shapes.items():
            if tuple(getattr(self, name).shape) != shape:
                raise ValueError(f"GaussianMap.{name} has shape {tuple(getattr(self, name).shape)}, expected {shape}")
        if tuple(self.log_scales.shape) not in ((n, 1), (n, 3)):
            raise ValueError(f"GaussianMap.log_scales has shape {tuple(self.log_scales.shape)}, expected ({n}, 1) "
                             f"(isotropic) or ({n}, 3)")

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def create(cls, means, scales, colors, opacities, quats=None, keyframe_ids=None, isotropic: bool = False,
               dtype: torch.dtype = torch.float32, requires_grad: bool = True) -> "GaussianMap":
        """From activated values: means (N, 3), scales (N,), (N, 1) or (N, 3) > 0, colors (N, 3), opacities (N,)
        in (0, 1), quats (N, 4) (default identity), keyframe_ids (N,) (default 0)."""
        means = torch.as_tensor(means, dtype=dtype)
        n = means.shape[0]
        scales = torch.as_tensor(scales, dtype=dtype)
        scales = scales.reshape(n, -1) if n else scales.reshape(0, 1 if isotropic or scales.ndim < 2 else scales.shape[-1])
        if scales.shape[1] not in (1, 3):
            raise ValueError(f"scales must be (N,), (N, 1) or (N, 3), got {tuple(scales.shape)}")
        if isotropic and scales.shape[1] == 3:
            raise ValueError("an isotropic map takes one scale per Gaussian")
        if not isotropic and scales.shape[1] == 1:
            scales = scales.expand(n, 3)
        if (scales <= 0).any() or not torch.isfinite(scales).all():
            raise ValueError("scales must be finite and > 0")
        opacities = torch.as_tensor(opacities, dtype=dtype).reshape(n)
        if ((opacities <= 0) | (opacities >= 1)).any():
            raise ValueError("opacities must lie in (0, 1)")
        quats = torch.tensor([[1.0, 0, 0, 0]], dtype=dtype).expand(n, 4) if quats is None else \
            torch.as_tensor(quats, dtype=dtype)
        ids = torch.zeros(n, dtype=torch.int64) if keyframe_ids is None else torch.as_tensor(keyframe_ids).long()
        params = [means, scales.log(), quats, torch.as_tensor(colors, dtype=dtype), torch.logit(opacities)]
        params = [p.clone().contiguous().requires_grad_(requires_grad) for p in params]
        return cls(*params, ids.clone())

    # -- activations --------------------------------------------------------------------------
    def __len__(self) -> int:
        return self.means.shape[0]

    @property
    def isotropic(self) -> bool:
        return self.log_scales.shape[1] == 1

    @property
    def scales(self) -> torch.Tensor:
        """(N, 3) standard deviations (an isotropic map repeats its one scale)."""
        return self.log_scales.exp().expand(len(self), 3)

    @property
    def opacities(self) -> torch.Tensor:
        return torch.sigmoid(self.logit_opacities)

    @property
    def rotations(self) -> torch.Tensor:
        """(N, 4) unit quaternions (identity for an isotropic map)."""
        if self.isotropic:
            return torch.tensor([1.0, 0, 0, 0], dtype=self.means.dtype).expand(len(self), 4)
        return self.quats / self.quats.norm(dim=1, keepdim=True).clamp_min(1e-12)

    def parameters(self) -> dict[str, torch.Tensor]:
        return {name: getattr(self, name) for name in PARAMETERS}

    def optimizer(self, lr: dict[str, float]) -> torch.optim.Adam:
        """Adam with one parameter group per attribute (``name`` in each group), learning rates by name."""
        return torch.optim.Adam([{"params": [p], "name": name, "lr": lr.get(name, 0.0)}
                                 for name, p in self.parameters().items()], eps=1e-15)

    def check_finite(self) -> None:
        """ValueError naming the attribute when a parameter holds NaN or infinity."""
        for name, p in self.parameters().items():
            # a NaN or infinity makes the sum non-finite: one reduction, and the element-wise test only then
            # (an overflowing sum of finite values is told apart there)
            if not torch.isfinite(p.detach().sum()) and not torch.isfinite(p).all():
                raise ValueError(f"GaussianMap.{name} holds {int((~torch.isfinite(p)).sum())} non-finite values")

    # -- add / remove / select ----------------------------------------------------------------
    def select(self, mask: torch.Tensor) -> "GaussianMap":
        """A new, detached map of the Gaussians where ``mask`` (N,) bool is true."""
        mask = torch.as_tensor(mask, dtype=torch.bool)
        params = [p.detach()[mask].clone().requires_grad_(p.requires_grad) for p in self.parameters().values()]
        return GaussianMap(*params, self.keyframe_ids[mask].clone())

    def _replace(self, optimizer: Optional[torch.optim.Optimizer], param_update, moment_update) -> None:
        """Swap each parameter for ``param_update(name, old)`` and each Adam moment for
        ``moment_update(name, moment)``, so that the optimizer keeps working on the new tensors."""
        new_params = {}
        for name, old in self.parameters().items():
            new = param_update(name, old.detach()).contiguous().requires_grad_(old.requires_grad)
            new_params[name] = new
            if optimizer is not None:
                group = next((g for g in optimizer.param_groups if g["params"][0] is old), None)
                if group is None:
                    raise ValueError(f"the optimizer does not hold GaussianMap.{name}")
                state = optimizer.state.pop(old, None)
                if state:
                    for key in ("exp_avg", "exp_avg_sq"):
                        state[key] = moment_update(name, state[key])
                    optimizer.state[new] = state
                group["params"][0] = new
        for name, new in new_params.items():
            setattr(self, name, new)

    def remove(self, mask: torch.Tensor, optimizer: Optional[torch.optim.Optimizer] = None) -> None:
        """Remove the Gaussians where ``mask`` (N,) is true; their Adam moments go with them."""
        keep = ~torch.as_tensor(mask, dtype=torch.bool)
        self._replace(optimizer, lambda _, t: t[keep], lambda _, m: m[keep])
        self.keyframe_ids = self.keyframe_ids[keep]

    def add(self, other: "GaussianMap", optimizer: Optional[torch.optim.Optimizer] = None) -> None:
        """Append ``other``'s Gaussians (same scale layout); their Adam moments start at zero."""
        if other.isotropic != self.isotropic:
            raise ValueError("cannot add an isotropic map to an anisotropic one (or the reverse)")
        extra = {name: p.detach().to(self.means.dtype) for name, p in other.parameters().items()}
        self._replace(optimizer, lambda name, t: torch.cat([t, extra[name]]),
                      lambda name, m: torch.cat([m, torch.zeros_like(extra[name])]))
        self.keyframe_ids = torch.cat([self.keyframe_ids, other.keyframe_ids])
