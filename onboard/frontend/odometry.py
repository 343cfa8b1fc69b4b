"""Keyframe-based stereo odometry: a pose for every frame, at frame rate, on CPU.

- Keyframe: stereo depth, ALIKED keypoints lifted to 3D (keyframe camera frame), matched to the
  previous keyframe with LightGlue; its pose is PnP + RANSAC on those matches (GICP of the depth
  clouds when inliers are few).
- Frames between keyframes: the keyframe's 3D points are tracked frame to frame by KLT (the search
  starts at their projection under a constant-velocity guess) and the pose is PnP against the
  keyframe; no network and no stereo depth on these frames.
- A new keyframe when the tracked points fall under ``min_tracked`` / ``min_tracked_ratio``, the
  camera moved ``max_translation_m`` / ``max_rotation_deg`` from the keyframe, or the KLT pose
  has fewer than ``prior_pose.min_inliers`` inliers. Its pose comes from LightGlue + PnP; when
  that has too few inliers, the KLT pose if there is one, else GICP of the two depth clouds (last:
  along a street GICP slides, PnP on a few points does not).
- Loss: no pose, a pose of quality under ``min_quality``, or a jump over ``max_step_m``. The
  odometry then re-initialises at the frame (constant-velocity guess, a new keyframe) and counts
  it in ``reset_counter`` (MAVLink ODOMETRY's reset_counter).

Frames: poses are ``T_world_cam`` of the rectified left camera (OpenCV axes); the world is the
first frame's camera unless ``initial_pose`` says otherwise.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from ..config import Config
from ..depth.stereo import StereoDepth, make_stereo_depth, to_gray
from ..geometry.camera import StereoCalibration
from ..geometry.se3 import inverse, rotation_angle_deg
from ..io.frames import StereoFrame
from .features import AlikedExtractor, Features, LightGlueMatcher
from .klt import KltTracker
from .prior_pose import PriorPose, register_depth, solve_pnp


@dataclass(frozen=True)
class OdometryResult:
    """The estimate of one frame.

    T_world_cam (4, 4); quality in [0, 1], or -1 on the frame where tracking was lost (the pose
    is then the constant-velocity guess); method: 'init', 'klt', 'keyframe', 'gicp' or 'lost';
    inliers: PnP inliers (GICP inlier points for 'gicp'); latency_s: compute time of this frame.
    """

    index: int
    stamp_ns: int
    T_world_cam: np.ndarray
    quality: float
    method: str
    is_keyframe: bool
    inliers: int
    tracked: int
    reset_counter: int
    latency_s: float


@dataclass
class _Keyframe:
    image: np.ndarray  # gray (H, W) uint8
    T_world_cam: np.ndarray
    depth: np.ndarray  # (H, W) float32 m, 0 = invalid
    features: Features
    points: np.ndarray  # (N, 3) keyframe-camera points of the features with depth (N <= len(features))
    uv: np.ndarray  # (N, 2) their pixels
    feature_index: np.ndarray  # (N,) their rows in ``features``


@dataclass
class _Track:
    """Keyframe points followed frame to frame: which of them (``ids``) and where (``uv``)."""

    image: np.ndarray
    ids: np.ndarray
    uv: np.ndarray


@dataclass
class OdometryStats:
    frames: int = 0
    keyframes: int = 0
    gicp: int = 0
    lost: int = 0
    stage_s: dict[str, float] = field(default_factory=dict)

    def add(self, stage: str, seconds: float) -> None:
        self.stage_s[stage] = self.stage_s.get(stage, 0.0) + seconds


def _depth_at(depth: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Nearest-pixel depth at (N, 2) pixels, 0 outside the image."""
    h, w = depth.shape
    u = np.rint(uv[:, 0]).astype(int)
    v = np.rint(uv[:, 1]).astype(int)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    out = np.zeros(len(uv), np.float32)
    out[inside] = depth[v[inside], u[inside]]
    return out


class StereoOdometry:
    """``process(frame) -> OdometryResult`` for a rectified stereo sequence (one instance per flight)."""

    def __init__(self, cfg: Config, calibration: Optional[StereoCalibration] = None,
                 stereo: Optional[StereoDepth] = None, extractor: Optional[AlikedExtractor] = None,
                 matcher: Optional[LightGlueMatcher] = None, initial_pose: np.ndarray = np.eye(4)) -> None:
        """calibration: the rectified rig of the frames (default: the config's ``rig``); the other parts are built
        from the config unless given (tests and the onboard process share loaded models this way)."""
        calibration = calibration or cfg.rig.calibration
        self.cfg = cfg
        self.intrinsics = calibration.intrinsics
        self.stereo = stereo or make_stereo_depth(cfg.stereo, calibration,
                                                  config_dir=None if cfg.source is None else cfg.resolve_path("."))
        self.extractor = extractor or AlikedExtractor(cfg.features)
        self.matcher = matcher or LightGlueMatcher(cfg.features)
        self.klt = KltTracker()
        self.initial_pose = np.asarray(initial_pose, dtype=np.float64)
        self.reset_counter = 0
        self.stats = OdometryStats()
        self._keyframe: Optional[_Keyframe] = None
        self._track: Optional[_Track] = None
        self._last: Optional[np.ndarray] = None  # T_world_cam of the previous frame
        self._velocity = np.eye(4)  # T_prev_cur of the last step (constant-velocity guess)
        self._pending_features: Optional[Features] = None  # computed for a keyframe-to-be
        self._pending_depth: Optional[np.ndarray] = None  # this frame's depth, once computed

    # -- public -------------------------------------------------------------------------------
    def process(self, frame: StereoFrame) -> OdometryResult:
        """Estimate the pose of ``frame`` (frames must come in time order)."""
        start = time.perf_counter()
        gray = to_gray(frame.left)
        self.stats.frames += 1
        if self._keyframe is None:
            self._make_keyframe(frame, gray, self.initial_pose)
            return self._result(frame, self.initial_pose, 1.0, "init", True, len(self._keyframe.points), start)
        kf = self._keyframe
        guess = self._last @ self._velocity
        T_kf_guess = inverse(kf.T_world_cam) @ guess
        klt, tracked = self._track_frame(gray, T_kf_guess)
        klt_ok = klt is not None and self._acceptable(klt)
        if klt_ok and klt.inliers >= self.cfg.prior_pose.min_inliers and not self._needs_keyframe(klt.T_kf_cur, tracked):
            return self._result(frame, kf.T_world_cam @ klt.T_kf_cur, klt.quality, "klt", False, klt.inliers, start,
                                tracked)
        # a keyframe: LightGlue + PnP against the keyframe (GICP fallback), else the KLT pose, else lost
        prior = self._keyframe_pose(frame)
        strong = prior is not None and prior.inliers >= self.cfg.prior_pose.min_inliers and self._acceptable(prior)
        if not strong and klt_ok:
            prior = klt  # a PnP pose, even on few points, beats GICP along a street (GICP slides along it)
        elif not strong:
            gicp = self._timed("gicp", register_depth, kf.depth, self._frame_depth(frame), self.intrinsics,
                               T_kf_guess, self.cfg.prior_pose)
            # LightGlue's PnP on a dozen inliers or more, else GICP, else whatever PnP found
            weak_pnp = prior
            ordered = [weak_pnp if weak_pnp is not None and weak_pnp.inliers >= 12 else None, gicp, weak_pnp]
            prior = next((p for p in ordered if p is not None and self._acceptable(p)), None)
        if prior is None:
            return self._reinitialise(frame, gray, guess, start)
        T_world_cam = kf.T_world_cam @ prior.T_kf_cur
        method = "keyframe" if prior is not klt else "klt"
        self.stats.gicp += prior.method == "gicp"
        self._make_keyframe(frame, gray, T_world_cam, features=self._pending_features, depth=self._pending_depth)
        return self._result(frame, T_world_cam, prior.quality, method if prior.method == "pnp" else "gicp", True,
                            prior.inliers, start, tracked)

    # -- steps --------------------------------------------------------------------------------
    def _timed(self, stage: str, fn, *args, **kwargs):
        t = time.perf_counter()
        out = fn(*args, **kwargs)
        self.stats.add(stage, time.perf_counter() - t)
        return out

    def _depth(self, frame: StereoFrame) -> np.ndarray:
        return self._timed("depth", self.stereo.compute, frame.left, frame.right).depth

    def _frame_depth(self, frame: StereoFrame) -> np.ndarray:
        """This frame's depth, computed once (GICP and the keyframe that may follow share it)."""
        if self._pending_depth is None:
            self._pending_depth = self._depth(frame)
        return self._pending_depth

    def _track_frame(self, gray: np.ndarray, T_kf_guess: np.ndarray) -> tuple[Optional[PriorPose], int]:
        """KLT of the keyframe points from the previous frame (search started at their projection under the
        constant-velocity guess) + PnP against the keyframe. Keeps the PnP inliers as the tracks."""
        kf, track = self._keyframe, self._track
        self._pending_depth = None
        self._pending_features = None
        T_guess_kf = inverse(T_kf_guess)
        predicted = kf.points[track.ids] @ T_guess_kf[:3, :3].T + T_guess_kf[:3, 3]
        in_front = predicted[:, 2] > 0.1
        uv_guess = track.uv.copy()
        uv_guess[in_front] = self.intrinsics.project(predicted[in_front])
        tracks = self._timed("klt", self.klt.track, track.image, track.uv, gray, uv_guess)
        ids, uv = track.ids[tracks.ok], tracks.uv[tracks.ok]
        prior = self._timed("pnp", solve_pnp, kf.points[ids], uv, self.intrinsics, self.cfg.prior_pose)
        if prior is None:
            self._track = _Track(gray, ids, uv)
            return None, len(ids)
        T_cur_kf = inverse(prior.T_kf_cur)
        p = kf.points[ids] @ T_cur_kf[:3, :3].T + T_cur_kf[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            err = np.linalg.norm(self.intrinsics.project(p) - uv, axis=1)
        keep = (p[:, 2] > 0) & (err < 2 * self.cfg.prior_pose.reprojection_px)
        self._track = _Track(gray, ids[keep], uv[keep])
        return prior, int(keep.sum())

    def _acceptable(self, prior: PriorPose) -> bool:
        """A usable relative pose: quality over ``min_quality`` and no jump from the previous frame."""
        return prior.quality >= self.cfg.odometry.min_quality and not self._jumped(self._keyframe.T_world_cam
                                                                                    @ prior.T_kf_cur)

    def _needs_keyframe(self, T_kf_cur: np.ndarray, tracked: int) -> bool:
        o = self.cfg.odometry
        kf_points = len(self._keyframe.points)
        return (tracked < o.min_tracked or tracked < o.min_tracked_ratio * kf_points
                or np.linalg.norm(T_kf_cur[:3, 3]) > o.max_translation_m
                or rotation_angle_deg(T_kf_cur[:3, :3]) > o.max_rotation_deg)

    def _jumped(self, T_world_cam: np.ndarray) -> bool:
        return float(np.linalg.norm(T_world_cam[:3, 3] - self._last[:3, 3])) > self.cfg.odometry.max_step_m

    def _keyframe_pose(self, frame: StereoFrame) -> Optional[PriorPose]:
        """ALIKED on this frame, LightGlue against the keyframe, PnP (None when there is no model)."""
        kf = self._keyframe
        features = self._timed("aliked", self.extractor.extract, frame.left)
        self._pending_features = features
        self._frame_depth(frame)  # the keyframe-to-be needs it
        matches = self._timed("lightglue", self.matcher.match, kf.features, features)
        # keyframe feature rows -> their 3D points
        row_to_point = np.full(len(kf.features), -1)
        row_to_point[kf.feature_index] = np.arange(len(kf.feature_index))
        point = row_to_point[matches.index0]
        has_3d = point >= 0
        return self._timed("pnp", solve_pnp, kf.points[point[has_3d]], features.keypoints[matches.index1[has_3d]],
                           self.intrinsics, self.cfg.prior_pose)

    def _make_keyframe(self, frame: StereoFrame, gray: np.ndarray, T_world_cam: np.ndarray,
                       features: Optional[Features] = None, depth: Optional[np.ndarray] = None) -> None:
        features = features if features is not None else self._timed("aliked", self.extractor.extract, frame.left)
        depth = depth if depth is not None else self._depth(frame)
        d = _depth_at(depth, features.keypoints)
        rows = np.nonzero((d > 0) & (d < self.cfg.odometry.max_point_depth_m))[0]
        uv = features.keypoints[rows].astype(np.float64)
        points = self.intrinsics.unproject(uv, d[rows])
        self._keyframe = _Keyframe(gray, T_world_cam, depth, features, points, uv, rows)
        self._track = _Track(gray, np.arange(len(rows)), uv.astype(np.float32))
        self._pending_features = None
        self._pending_depth = None
        self.stats.keyframes += 1

    def _reinitialise(self, frame: StereoFrame, gray: np.ndarray, guess: np.ndarray, start: float) -> OdometryResult:
        """Tracking lost: a new keyframe at the constant-velocity guess, counted in ``reset_counter``."""
        self.reset_counter += 1
        self.stats.lost += 1
        self._make_keyframe(frame, gray, guess, depth=self._pending_depth)
        return self._result(frame, guess, -1.0, "lost", True, 0, start)

    def _result(self, frame: StereoFrame, T_world_cam: np.ndarray, quality: float, method: str,
                is_keyframe: bool, inliers: int, start: float, tracked: Optional[int] = None) -> OdometryResult:
        if self._last is not None and method != "lost":
            self._velocity = inverse(self._last) @ T_world_cam
        self._last = T_world_cam
        tracked = len(self._track.ids) if tracked is None else tracked
        latency = time.perf_counter() - start
        return OdometryResult(frame.index, frame.stamp_ns, T_world_cam.copy(), float(quality), method, is_keyframe,
                              int(inliers), int(tracked), self.reset_counter, latency)
