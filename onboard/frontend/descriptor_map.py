"""ALIKED's dense descriptor map, kept as its four multi-scale components and sampled at points.

ALIKED's map is ``normalize(cat(c1, up2(c2), up8(c3), up32(c4)))`` over channels, at full
resolution with 128 channels (157 MB for 640x480). It is never materialised on board: the
descriptor head and the tracker's warping loss (the paper's LF_j at warped points) only read it
at points, and an align-corners upsample read at an integer pixel is the component read at the
same normalised coordinate. This module is used inside the exported ONNX graph and on board.

components: c1 (1, 32, H, W), c2 (1, 32, H/2, W/2), c3 (1, 32, H/8, W/8), c4 (1, 32, H/32, W/32).
"""

from __future__ import annotations

import torch
from torch.nn import functional as F


def pixel_descriptors(components: list[torch.Tensor], xy: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """The map at integer pixels xy (Q, 2) (x, y), clamped into the image -> (Q, D).

    Each component is read bilinearly (align corners) at the pixel's position in its own grid, from a
    channels-last copy by row gathers (a channel-major read costs a cache miss per channel).
    """
    x = xy[:, 0].clamp(0, width - 1)
    y = xy[:, 1].clamp(0, height - 1)
    channels = []
    for c in components:
        _, depth, h, w = c.shape
        rows = c.reshape(depth, h * w).t()  # (h * w, depth)
        # align-corners: pixel x of the full grid lies at x (w - 1) / (W - 1) of this one
        cx = x * ((w - 1) / max(width - 1, 1))
        cy = y * ((h - 1) / max(height - 1, 1))
        x0 = torch.floor(cx).clamp(max=w - 1)
        y0 = torch.floor(cy).clamp(max=h - 1)
        fx = (cx - x0)[:, None]
        fy = (cy - y0)[:, None]
        x0, y0 = x0.long(), y0.long()
        x1 = (x0 + 1).clamp(max=w - 1)
        y1 = (y0 + 1).clamp(max=h - 1)
        top = rows[y0 * w + x0] * (1 - fx) + rows[y0 * w + x1] * fx
        bottom = rows[y1 * w + x0] * (1 - fx) + rows[y1 * w + x1] * fx
        channels.append(top * (1 - fy) + bottom * fy)
    stacked = torch.cat(channels, dim=1)  # (Q, D)
    return stacked / torch.linalg.vector_norm(stacked, dim=1, keepdim=True).clamp_min(1e-12)


def sample_descriptors(components: list[torch.Tensor], xy: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Bilinear read of the map at sub-pixel points xy (P, 2) -> (P, D), as ``grid_sample(align_corners=True)``
    with zero padding on the materialised map."""
    base = torch.floor(xy)
    corners = torch.stack([base + base.new_tensor(d) for d in ((0, 0), (1, 0), (0, 1), (1, 1))])  # (4, P, 2)
    weights = (1 - (xy[None] - corners).abs()).prod(dim=2)  # (4, P)
    inside = ((corners[..., 0] >= 0) & (corners[..., 0] <= width - 1)
              & (corners[..., 1] >= 0) & (corners[..., 1] <= height - 1))
    values = pixel_descriptors(components, corners.reshape(-1, 2), height, width).view(4, xy.shape[0], -1)
    return (values * (weights * inside)[..., None]).sum(dim=0)


def dense_map(components: list[torch.Tensor]) -> torch.Tensor:
    """Materialise the (1, D, H, W) map (tests and visualisation only: 157 MB at 640x480)."""
    size = components[0].shape[-2:]
    ups = [components[0]] + [F.interpolate(c, size=size, mode="bilinear", align_corners=True) for c in components[1:]]
    stacked = torch.cat(ups, dim=1)
    return stacked / torch.linalg.vector_norm(stacked, dim=1, keepdim=True).clamp_min(1e-12)
