"""The relative pose of two stereo keyframes from their features: LightGlue between the reference keyframe's
keypoints that have stereo depth and the other keyframe's keypoints, then PnP + RANSAC of the reference's 3D points
against their matches. The odometry poses its keyframes with it; offboard loop closure verifies loops with it.

Frames: ``T_ref_cur``, the pose of the current (query) camera in the reference keyframe's camera frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from ..config import PriorPoseConfig
from ..geometry.camera import PinholeIntrinsics
from .features import Features, LightGlueMatcher, Matches
from .prior_pose import PriorPose, solve_pnp


@dataclass
class RelativePose:
    """matches: LightGlue's between the reference (index0) and the current keyframe (index1); prior: PnP on them
    (None: too few matches or no RANSAC model)."""

    matches: Matches
    prior: Optional[PriorPose]

    @property
    def inliers(self) -> int:
        return self.prior.inliers if self.prior is not None else 0


def relative_pose(matcher: LightGlueMatcher, reference: Features, points_ref: np.ndarray, current: Features,
                  intr: PinholeIntrinsics, cfg: PriorPoseConfig = PriorPoseConfig()) -> RelativePose:
    """reference: the keyframe's N keypoints that have stereo depth, points_ref (N, 3) those keypoints lifted in its
    camera frame; current: the other keyframe's features; intr: the (rectified) camera of both."""
    if len(points_ref) != len(reference):
        raise ValueError(f"{len(points_ref)} points for {len(reference)} reference keypoints")
    matches = matcher.match(reference, current)
    prior = solve_pnp(np.asarray(points_ref)[matches.index0], current.keypoints[matches.index1], intr, cfg)
    return RelativePose(matches, prior)
