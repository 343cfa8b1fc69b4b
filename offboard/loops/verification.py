"""Loop verification and the loop constraint (the paper's): a place-recognition candidate becomes a loop when the
front end's relative pose of the two keyframes (LightGlue + PnP + RANSAC, :func:`onboard.frontend.relative_pose`)
has at least ``loop.min_inliers`` inliers, a correction of the onboard poses that the path flown between them can
explain, and the match's submap rendered at that pose looks like the query keyframe's stored image (masked PSNR at
least ``loop.min_render_psnr_db``: a place that looks alike only in its features, e.g. a repeated texture, renders
differently where its geometry and the rest of its look differ); its relative pose is then refined by registering
the query keyframe into the match's submap: that submap rendered from the PnP prior, the pose optimised by the
onboard tracking's render + warp loss against the query keyframe's stored image
(:func:`onboard.tracking.gs_tracker.track`, the map frozen). The warp term's 3D points are the match keyframe's stereo
points (``loop.warp_points: stereo``, the depth its submap was seeded from: sharper than
the isotropic map's rendered depth at its edges) or, as onboard, its keypoints lifted with the rendered depth
(``rendered``).

Frames: ``T_match_query`` is the pose of the query camera in the match keyframe's camera frame.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import torch

from onboard.config import Config
from onboard.frontend.features import AlikedExtractor, LightGlueMatcher
from onboard.frontend.relative_pose import relative_pose
from onboard.geometry.se3 import inverse, rotation_angle_deg, transform_points
from onboard.mapping.view import MappingView
from onboard.splat.render import render
from onboard.tracking.gs_tracker import WarpTerms, track, warp_terms

from ..evaluation.image_metrics import psnr
from ..flight_keyframes import FlightKeyframes
from ..refine.structure import resize_rgb
from .place_recognition import Candidate


@dataclass
class Loop:
    """One candidate and what became of it. matches / inliers: LightGlue matches and PnP inliers; accepted and
    reason ('' when accepted); T_pnp / T_match_query (4, 4): the PnP prior and the constraint (refined when the
    registration was accepted); refined: whether it was; rms_px: reprojection RMS of the inliers under the constraint;
    correction_m / correction_deg: how far the constraint moves the query from the onboard poses; render_psnr_db /
    render_coverage: the match's submap rendered at the PnP pose against the query image (PSNR where the silhouette
    is > 0.99, and that mask's share of the image; NaN without a stored image); sigmas (6,):
    rotation (rad) x 3 then translation (m) x 3, GTSAM's Pose3 order; seconds: verification, registration."""

    query: int
    match: int
    score: float
    matches: int = 0
    inliers: int = 0
    accepted: bool = False
    reason: str = ""
    T_pnp: Optional[np.ndarray] = None
    T_match_query: Optional[np.ndarray] = None
    refined: bool = False
    refine_reason: str = ""
    rms_px: float = float("nan")
    correction_m: float = float("nan")
    correction_deg: float = float("nan")
    render_psnr_db: float = float("nan")
    render_coverage: float = float("nan")
    sigmas: Optional[np.ndarray] = None
    seconds: dict = field(default_factory=dict)
    inlier_pairs: Optional["_Inliers"] = field(default=None, repr=False)


@dataclass
class _Inliers:
    """The PnP inliers of a loop: points_match (I, 3) in the match's camera frame, uv_query (I, 2) their pixels in
    the query, keypoints_match (I, 2) and descriptors_match (I, D) the match's keypoints."""

    points_match: np.ndarray
    uv_query: np.ndarray
    keypoints_match: np.ndarray
    descriptors_match: np.ndarray


def _reprojection(points_match: np.ndarray, uv_query: np.ndarray, T_match_query: np.ndarray, intr) -> np.ndarray:
    p = transform_points(inverse(T_match_query), points_match)
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.linalg.norm(intr.project(p) - uv_query, axis=1)
    return np.where(p[:, 2] > 0, err, np.inf)


class LoopVerifier:
    """Verifies candidates (:meth:`verify`) and builds the constraints of accepted ones (:meth:`constrain`) on one
    flight's keyframes."""

    def __init__(self, keyframes: FlightKeyframes, cfg: Config, matcher: LightGlueMatcher,
                 extractor: Optional[AlikedExtractor] = None) -> None:
        """extractor: for the query image's dense descriptor map (the warp loss's descriptor term); None: that term
        is off."""
        self.keyframes, self.cfg, self.matcher, self.extractor = keyframes, cfg, matcher, extractor
        self.path_m = keyframes.path_length_m()

    def verify(self, candidate: Candidate) -> Loop:
        """LightGlue + PnP between the match (reference, its 3D points) and the query; the inlier and drift gates."""
        t0 = time.perf_counter()
        kf, lc = self.keyframes, self.cfg.loop
        q, m = candidate.query, candidate.match
        loop = Loop(q, m, candidate.score)
        ref, points = kf.keypoints(m)
        cur, _ = kf.keypoints(q)
        rel = relative_pose(self.matcher, ref, points, cur, kf.intrinsics, self.cfg.prior_pose)
        loop.matches, loop.inliers = len(rel.matches), rel.inliers
        loop.seconds["verification"] = time.perf_counter() - t0
        if rel.prior is None or rel.inliers < lc.min_inliers:
            loop.reason = f"{rel.inliers} inliers < {lc.min_inliers}"
            return loop
        loop.T_pnp = loop.T_match_query = rel.prior.T_kf_cur
        i0, i1 = rel.matches.index0, rel.matches.index1
        err = _reprojection(points[i0], cur.keypoints[i1].astype(np.float64), loop.T_pnp, kf.intrinsics)
        inl = i0[err < self.cfg.prior_pose.reprojection_px], i1[err < self.cfg.prior_pose.reprojection_px]
        pairs = _Inliers(points[inl[0]], cur.keypoints[inl[1]].astype(np.float64), ref.keypoints[inl[0]],
                         ref.descriptors[inl[0]])
        onboard = inverse(kf.nodes[m].T_world_cam) @ kf.nodes[q].T_world_cam
        correction = inverse(onboard) @ loop.T_pnp
        loop.correction_m = float(np.linalg.norm(correction[:3, 3]))
        loop.correction_deg = rotation_angle_deg(correction[:3, :3])
        allowed = lc.max_drift_fraction * abs(self.path_m[q] - self.path_m[m]) + lc.max_drift_floor_m
        if loop.correction_m > allowed:
            loop.reason = f"correction {loop.correction_m:.1f} m > {allowed:.1f} m the path flown can explain"
            return loop
        if lc.min_render_psnr_db > 0:
            loop.reason = self._render_check(loop)
            if loop.reason:
                return loop
        loop.accepted, loop.inlier_pairs = True, pairs
        return loop

    def _render_check(self, loop: Loop) -> str:
        """The match's submap rendered at the PnP pose against the query image: '' when it passes (or the query has
        no stored image to compare with), else why not."""
        kf, lc = self.keyframes, self.cfg.loop
        image = kf.image(loop.query)
        if image is None:
            return ""
        camera = kf.intrinsics.scaled(lc.render_scale)
        with torch.no_grad():
            out = render(kf.map_submap(loop.match).gaussians, camera, kf.nodes[loop.match].T_world_cam @ loop.T_pnp)
        mask = out.silhouette.numpy() > 0.99
        loop.render_coverage = float(mask.mean())
        if loop.render_coverage < lc.min_render_coverage:
            return (f"the match's submap covers {loop.render_coverage:.0%} of the query's view < "
                    f"{lc.min_render_coverage:.0%}")
        loop.render_psnr_db = psnr(out.color.numpy(), resize_rgb(image, camera).numpy(), mask)
        if loop.render_psnr_db < lc.min_render_psnr_db:
            return (f"the match's submap rendered at the loop pose: {loop.render_psnr_db:.1f} dB < "
                    f"{lc.min_render_psnr_db:.1f} dB against the query image")
        return ""

    def injected(self, query: int, match: int, T_match_query: np.ndarray) -> Loop:
        """A loop passed without verification (a test of what follows it), with the minimum inliers' sigmas and no
        registration."""
        lc = self.cfg.loop
        T = np.asarray(T_match_query, np.float64)
        return Loop(query, match, 0.0, lc.min_inliers, lc.min_inliers, True, "", T.copy(), T.copy(),
                    refine_reason="injected", rms_px=1.0,
                    sigmas=np.array([np.radians(lc.sigma_rotation_deg)] * 3 + [lc.sigma_translation_m] * 3))

    def constrain(self, loop: Loop) -> Loop:
        """An accepted loop's constraint: registered into the match's submap (``loop.refine``), with its residual and
        sigmas."""
        if loop.refine_reason == "injected":
            return loop
        if loop.inlier_pairs is None:
            raise ValueError("constrain() takes a loop that verify() accepted")
        if self.cfg.loop.refine:
            self._refine(loop, loop.inlier_pairs)
        self._finish(loop, loop.inlier_pairs)
        return loop

    def _refine(self, loop: Loop, pairs: "_Inliers") -> None:
        """Register the query keyframe into the match's submap from the PnP prior (render + warp loss)."""
        t0 = time.perf_counter()
        kf, cfg = self.keyframes, self.cfg
        image = kf.image(loop.query)
        if image is None:
            loop.refine_reason = "the query keyframe has no stored image"
            return
        gaussians = kf.map_submap(loop.match).gaussians
        camera = kf.intrinsics.scaled(cfg.loop.render_scale)
        T_world_match = kf.nodes[loop.match].T_world_cam
        T_start = T_world_match @ loop.T_pnp
        view = MappingView(kf.nodes[loop.query].keyframe_id, camera, resize_rgb(image, camera),
                           torch.zeros(camera.height, camera.width), T_start, np.zeros((0, 3)))
        descriptor_map = None
        if self.extractor is not None and cfg.tracking.gamma > 0:
            descriptor_map = self.extractor.extract(image, with_descriptor_map=True).descriptor_map
        if cfg.loop.warp_points == "rendered":
            with torch.no_grad():
                rendered = render(gaussians, camera, T_world_match)
            terms = warp_terms(rendered, T_world_match, pairs.keypoints_match, pairs.descriptors_match,
                               pairs.uv_query, descriptor_map, camera, cfg.loop.render_scale, cfg.tracking,
                               gaussians.means.dtype)
        else:
            near = pairs.points_match[:, 2] < cfg.tracking.max_keypoint_depth_m
            s, dtype = cfg.loop.render_scale, gaussians.means.dtype
            terms = WarpTerms(torch.as_tensor(transform_points(T_world_match, pairs.points_match[near]), dtype=dtype),
                              torch.as_tensor((pairs.uv_query[near] + 0.5) * s - 0.5, dtype=dtype),
                              torch.as_tensor(pairs.descriptors_match[near], dtype=dtype), descriptor_map, s)
        tracking = cfg.tracking.model_copy(update={"iterations": cfg.loop.refine_iterations,
                                                   "patience": cfg.loop.refine_patience})
        result = track(gaussians, view, T_start, terms, tracking)
        loop.seconds["registration"] = time.perf_counter() - t0
        if not result.accepted:
            loop.refine_reason = result.reason
            return
        loop.T_match_query = inverse(T_world_match) @ result.T_world_cam
        loop.refined = True

    def _finish(self, loop: Loop, pairs: "_Inliers") -> None:
        """Residuals under the constraint and its sigmas: larger with fewer inliers and a larger residual."""
        err = _reprojection(pairs.points_match, pairs.uv_query, loop.T_match_query, self.keyframes.intrinsics)
        err = err[np.isfinite(err)]
        loop.rms_px = float(np.sqrt(np.mean(err ** 2))) if len(err) else float("inf")
        lc = self.cfg.loop
        factor = np.sqrt(lc.min_inliers / max(loop.inliers, 1)) * max(loop.rms_px, 0.25)
        loop.sigmas = np.array([np.radians(lc.sigma_rotation_deg) * factor] * 3 + [lc.sigma_translation_m * factor] * 3)
