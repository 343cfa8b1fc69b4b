"""Pure-torch rasterization of projected Gaussians: the test oracle of the compiled kernel (not in
the hot path). Same rules as the kernel: front-to-back by depth, alpha = min(0.99, o * G), a
Gaussian under alpha 1/255 is skipped, a pixel stops before the Gaussian that would bring its
transmittance under 1e-4. Gradients by autograd. Pixel (row i, column j) is at (x, y) = (j, i).
"""

from __future__ import annotations

import torch

ALPHA_MAX = 0.99
ALPHA_MIN = 1.0 / 255.0
T_MIN = 1e-4


def rasterize_reference(means2d: torch.Tensor, conics: torch.Tensor, colors: torch.Tensor,
                        opacities: torch.Tensor, depths: torch.Tensor, radii: torch.Tensor, width: int,
                        height: int, background: torch.Tensor, rows_per_chunk: int = 16):
    """(N, 2), (N, 3), (N, 3), (N,), (N,), (N,) int -> color (H, W, 3), depth (H, W), silhouette (H, W).

    Only Gaussians with radius > 0 are drawn; rows are processed in chunks against the Gaussians
    whose 3-sigma box reaches them.
    """
    drawn = torch.nonzero(radii > 0).squeeze(1)
    order = drawn[torch.argsort(depths[drawn].detach(), stable=True)]
    dtype = means2d.dtype
    color_rows, depth_rows, sil_rows = [], [], []
    xs = torch.arange(width, dtype=dtype)
    r = radii[order].to(dtype)
    v = means2d[order, 1].detach()
    for y0 in range(0, height, rows_per_chunk):
        y1 = min(height, y0 + rows_per_chunk)
        near = (v + r >= y0) & (v - r <= y1 - 1)
        idx = order[near]
        ys = torch.arange(y0, y1, dtype=dtype)
        px = xs[None, :].expand(y1 - y0, width).reshape(-1)
        py = ys[:, None].expand(y1 - y0, width).reshape(-1)
        dx = px[:, None] - means2d[idx, 0][None, :]
        dy = py[:, None] - means2d[idx, 1][None, :]
        a, b, c = conics[idx, 0], conics[idx, 1], conics[idx, 2]
        power = -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy
        alpha = torch.clamp(opacities[idx][None, :] * torch.exp(power), max=ALPHA_MAX)
        alpha = torch.where((power <= 0) & (alpha >= ALPHA_MIN), alpha, torch.zeros_like(alpha))
        transmit_after = torch.cumprod(1 - alpha, dim=1)
        included = transmit_after >= T_MIN  # a prefix: transmittance only falls
        alpha = torch.where(included, alpha, torch.zeros_like(alpha))
        transmit_after = torch.cumprod(1 - alpha, dim=1)
        ones = torch.ones_like(transmit_after[:, :1])
        transmit_before = torch.cat([ones, transmit_after[:, :-1]], dim=1)
        weights = alpha * transmit_before  # (P, n)
        final_t = transmit_after[:, -1] if idx.numel() else ones[:, 0]
        color = weights @ colors[idx] + final_t[:, None] * background[None, :]
        depth = weights @ depths[idx]
        color_rows.append(color.view(y1 - y0, width, 3))
        depth_rows.append(depth.view(y1 - y0, width))
        sil_rows.append((1 - final_t).view(y1 - y0, width))
    return torch.cat(color_rows), torch.cat(depth_rows), torch.cat(sil_rows)
