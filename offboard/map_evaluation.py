"""Map quality on held-out frames (evaluation only): input frames that were not keyframes (so never fitted), from the
flight's input log, at poses from the onboard flight log carried into the optimised frame.

A held-out frame at stamp t after keyframe k (the last keyframe at or before t, in the same submap) gets
``T_opt(k) @ inv(T_log(k)) @ T_log(t)``: the optimised pose of k and the onboard stream's motion from k to t (both
``T_log`` from the flight log's ``/slam/pose``, one stream, so that a late map correction sent between them is the
only error). PSNR / SSIM are masked by the render's silhouette (> 0.5); the coverage (that mask's share of the image)
is reported beside them, since a map that covers less can score higher; two maps can also be scored on the same
pixels (one render's mask for both).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

from onboard.geometry.camera import PinholeIntrinsics
from onboard.geometry.se3 import inverse
from onboard.io.mcap_log import McapLogReader, read_poses
from onboard.runtime.flight_log import POSE
from onboard.splat.gaussians import GaussianMap
from onboard.splat.render import render

from .evaluation.image_metrics import psnr, ssim
from .refine.structure import resize_rgb

SILHOUETTE_MASK = 0.5


@dataclass
class HeldOutView:
    """stamp_ns; submap_id: the submap it lies in; camera (render scale); image (h, w, 3) float32 in [0, 1];
    T_world_cam (4, 4) in the optimised frame."""

    stamp_ns: int
    submap_id: int
    camera: PinholeIntrinsics
    image: torch.Tensor
    T_world_cam: np.ndarray


@dataclass
class ViewScore:
    """PSNR / SSIM over ``mask`` (h, w) bool, the pixels scored; coverage: the mask's share of the image."""

    psnr: float
    ssim: float
    coverage: float
    mask: np.ndarray


def held_out_poses(keyframe_spans: dict[int, tuple[np.ndarray, np.ndarray]], log_stamps: np.ndarray,
                   log_poses: np.ndarray, stride: int, per_submap: int) -> list[tuple[int, int, np.ndarray]]:
    """(stamp, submap id, T_world_cam) of the held-out frames. keyframe_spans: submap id -> (its keyframe stamps (K,)
    sorted, their optimised poses (K, 4, 4)); log_stamps (N,) sorted and log_poses (N, 4, 4): the onboard stream.
    Every ``stride``-th logged frame inside a submap's keyframe span that is not a keyframe, at most ``per_submap``
    of them evenly spread; frames whose keyframe is not in the log are skipped."""
    index = {int(s): i for i, s in enumerate(log_stamps.tolist())}
    out = []
    for sid, (stamps, poses) in sorted(keyframe_spans.items()):
        if len(stamps) < 2:
            continue
        inside = np.flatnonzero((log_stamps > stamps[0]) & (log_stamps < stamps[-1]))
        inside = inside[~np.isin(log_stamps[inside], stamps)][::stride]
        if len(inside) > per_submap:
            inside = inside[np.linspace(0, len(inside) - 1, per_submap).round().astype(int)]
        for i in inside:
            k = int(np.searchsorted(stamps, log_stamps[i], side="right")) - 1
            at_k = index.get(int(stamps[k]))
            if at_k is None:
                continue
            T = poses[k] @ inverse(log_poses[at_k]) @ log_poses[i]
            out.append((int(log_stamps[i]), sid, T))
    return out


def held_out_views(keyframe_spans: dict[int, tuple[np.ndarray, np.ndarray]], input_log, flight_log,
                   camera: PinholeIntrinsics, stride: int, per_submap: int) -> list[HeldOutView]:
    """:func:`held_out_poses` with their left images from ``input_log`` (an MCAP log of stereo frames) resized to
    ``camera``; the poses from ``flight_log``'s ``/slam/pose``."""
    log_stamps, log_poses = read_poses(flight_log, POSE)
    order = np.argsort(log_stamps, kind="stable")
    wanted = {s: (sid, T) for s, sid, T in held_out_poses(keyframe_spans, log_stamps[order], log_poses[order],
                                                         stride, per_submap)}
    views = []
    for frame in McapLogReader(input_log):
        hit = wanted.get(int(frame.stamp_ns))
        if hit is not None:
            views.append(HeldOutView(int(frame.stamp_ns), hit[0], camera, resize_rgb(frame.left, camera), hit[1]))
    return views


def render_view(gaussians: GaussianMap, view: HeldOutView) -> tuple[np.ndarray, np.ndarray]:
    """``gaussians`` rendered at ``view``: color (h, w, 3) float32 in [0, 1] and its silhouette > 0.5 (h, w) bool."""
    with torch.no_grad():
        out = render(gaussians, view.camera, view.T_world_cam)
    return out.color.clamp(0, 1).numpy(), out.silhouette.numpy() > SILHOUETTE_MASK


def score_render(color: np.ndarray, view: HeldOutView, mask: np.ndarray) -> ViewScore:
    """PSNR / SSIM of a render ``color`` (h, w, 3) against ``view``'s image over ``mask`` (h, w) bool; nothing to
    score: NaN."""
    if not mask.any():
        return ViewScore(float("nan"), float("nan"), 0.0, mask)
    image = view.image.numpy()
    return ViewScore(psnr(color, image, mask), ssim(color, image, mask), float(mask.mean()), mask)


def to_uint8(color: np.ndarray) -> np.ndarray:
    """A render's color (h, w, 3) in [0, 1] as uint8."""
    return (color * 255 + 0.5).astype(np.uint8)


def score_view(gaussians: GaussianMap, view: HeldOutView, mask: Optional[np.ndarray] = None
               ) -> tuple[ViewScore, np.ndarray]:
    """PSNR / SSIM of ``gaussians`` rendered at ``view`` against its image over ``mask`` (h, w) bool (default: the
    render's silhouette > 0.5; another render's mask compares two maps on the same pixels) and the render (h, w, 3)
    uint8. Nothing to score: NaN."""
    color, silhouette = render_view(gaussians, view)
    return score_render(color, view, silhouette if mask is None else mask), to_uint8(color)


def mean_scores(scores: list[ViewScore]) -> dict:
    """Mean PSNR / SSIM / coverage of the scored views (NaN ones left out), and how many there were."""
    ok = [s for s in scores if np.isfinite(s.psnr)]
    if not ok:
        return {"psnr": None, "ssim": None, "coverage": None, "views": 0}
    return {"psnr": float(np.mean([s.psnr for s in ok])), "ssim": float(np.mean([s.ssim for s in ok])),
            "coverage": float(np.mean([s.coverage for s in ok])), "views": len(ok)}
