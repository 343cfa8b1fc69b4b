"""Keyframe-based stereo odometry: a pose for every frame, at frame rate, on CPU.

- Keyframe: stereo depth, ALIKED keypoints lifted to 3D (keyframe camera frame), matched to the
  previous keyframe with LightGlue; its pose is PnP + RANSAC on those matches (GICP of the depth
  clouds when inliers are few).
- Frames between keyframes: the keyframe's 3D points are tracked frame to frame by KLT (the search
  starts at their projection under a constant-velocity guess, in time: frames dropped upstream make
  the step longer) and the pose is PnP against the keyframe; no network and no stereo depth on
  these frames.
- A new keyframe when the keyframe's own points tracked fall under ``min_tracked`` /
  ``min_tracked_ratio``, the camera moved ``max_translation_m`` / ``max_rotation_deg`` from the
  keyframe, or the KLT pose is weak (fewer than ``prior_pose.min_inliers`` inliers).

Two ways to make keyframes:

- ``async_keyframes`` (default, the onboard process): the frame path never waits and never runs a
  network. The frame's KLT pose goes out at once and the keyframe (ALIKED, dense depth; posed by
  LightGlue + PnP against the previous keyframe when the tracker's pose was weak and that is strong
  and agrees, else at the tracker's pose) is built in a background thread at lower priority; frames
  keep tracking the old keyframe until it is ready. The first frame too: a keyframe of its corners
  (their stereo search started from the dense depth) poses it at once and its learned keyframe comes
  from the background (built in the frame path, its 0.3 s let the next frames go: urban at 10 Hz the
  first frame posed after it came past ``max_untracked_s``, a reset that could repeat a dozen times).
  When the tracked
  points thin out (under ``tracker_min_points``) Shi-Tomasi corners with a sparse stereo depth
  (``sparse_stereo.py``, about a millisecond) are added to the keyframe's points; when even then
  KLT keeps fewer than that with a weak pose (the image shears too much for its window, as on a
  road at 10 Hz), the tracker switches to ORB keypoints matched frame to frame near their predicted
  positions (``orb_matching.py``, ~35 ms a frame with their sparse stereo depth), their 3D points
  in the keyframe's frame, and goes back to KLT when a keyframe it adopts tracks well. When
  KLT (or ORB) from the previous frame gives no pose, KLT straight from the keyframe's image is
  tried; when that fails too, the tracker re-anchors: a keyframe of this frame's corners and ORB
  points at the constant-velocity guess, its learned keyframe built in the background. The frame
  gets no pose ('untracked': a guess is no measurement, so it is not sent) and, as the estimate
  does not jump, this is no reset; only after ``max_untracked_s`` without a pose is tracking lost:
  the re-anchored pose goes out with quality -1 and ``reset_counter`` counts it.
  :class:`KeyframeBudget` cuts the keyframes' cost when the frame path falls behind (frames missing
  between the ones it gets); ``degraded()`` says so.
- inline (``async_keyframes: false``, the offline benchmark: figures free of thread timing): the
  keyframe is made in the frame's own call. When the KLT pose is weak: LightGlue + PnP against the
  keyframe, else the KLT pose if there is one, else GICP of the two depth clouds (last: along a
  street GICP slides, PnP on a few points does not).

Loss: no pose, a pose of quality under ``min_quality``, or a jump over ``max_step_m`` (per frame
interval of ``rig.rate_hz``: a gap of dropped frames allows a longer step). The odometry then
re-initialises at the frame (constant-velocity guess, a new keyframe) and counts it in
``reset_counter`` (MAVLink ODOMETRY's reset_counter).

Frames: poses are ``T_world_cam`` of the rectified left camera (OpenCV axes); the world is the
first frame's camera unless ``initial_pose`` says otherwise.
"""

from __future__ import annotations

import collections
import os
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable, Optional

import cv2
import numpy as np

from ..config import Config
from ..depth.factory import make_stereo_depth
from ..depth.stereo import StereoDepth, to_gray
from ..geometry.camera import StereoCalibration
from ..geometry.se3 import inverse, rotation_angle_deg, se3_exp, se3_log, transform_points
from ..io.errors import log
from ..io.frames import StereoFrame
from .features import REPO_MODELS, AlikedExtractor, Features, LightGlueMatcher
from .keyframe_record import KeyframeRecord
from .klt import KltTracker
from .orb_matching import OrbMatcher
from .prior_pose import PriorPose, better_prior, register_depth, solve_pnp
from .relative_pose import relative_pose
from .sparse_stereo import STEREO_KLT, sparse_stereo_depth


MAX_EXTRAPOLATION_S = 1.0  # a longer gap between frames is bridged by one second of constant velocity
RECENT_FRAMES_S = 2.0  # how far back a keyframe adopted late is tracked through the frames since it
CATCH_UP_STEPS = 8  # through at most this many of them (evenly spaced), 10-20 ms each at 640x480
CATCH_UP_PASSES = 3  # the keyframe worker's passes through the frames posed while it built and caught up
ORB_WIDER_SEARCH = 3.0  # the ORB mode's second search, when the first found too few inliers: this times the radius


@dataclass(frozen=True)
class OdometryResult:
    """The estimate of one frame.

    T_world_cam (4, 4); quality in [0, 1], or -1 on the frame where tracking was lost (the pose
    is then the constant-velocity guess); method: 'init', 'klt', 'keyframe', 'gicp', 'lost' or
    'untracked' (``async_keyframes``: no pose could be measured for this frame, tracking re-anchored
    at the guess; T_world_cam is that guess, quality 0, and ``posed`` is False: not a pose to send);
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

    @property
    def posed(self) -> bool:
        """Whether T_world_cam was measured (or re-initialised at), i.e. is a pose to send."""
        return self.method != "untracked"


@dataclass
class _Keyframe:
    image: np.ndarray  # gray (H, W) uint8
    T_world_cam: np.ndarray
    depth: Optional[np.ndarray]  # (H, W) float32 m, 0 = invalid; None for a corner keyframe (no dense depth)
    features: Features  # the N keypoints that have stereo depth (what later frames are matched to)
    points: np.ndarray  # (N + M, 3) keyframe-camera points: the N keypoints', then M corners the tracker added
    uv: np.ndarray  # (N, 2) the keypoints' pixels in the keyframe image
    record: Optional[KeyframeRecord] = None  # what the keyframe sink gets (dense keyframes, with a sink only)


@dataclass
class _Track:
    """Keyframe points followed frame to frame: which of them (``ids``) and where (``uv``)."""

    image: np.ndarray
    ids: np.ndarray
    uv: np.ndarray


@dataclass
class _OrbPoints:
    """The ORB mode's points, as seen in the previous frame: (N, 3) in the keyframe camera frame, their pixels (N, 2)
    and upright ORB descriptors (N, 32) there."""

    points: np.ndarray
    uv: np.ndarray
    desc: np.ndarray


@dataclass
class OdometryStats:
    frames: int = 0
    keyframes: int = 0
    keyframes_dropped: int = 0  # built in the background, not adopted: too few of their points reached the frame
    gicp: int = 0
    stage_s: dict[str, float] = field(default_factory=dict)
    # why keyframes were made: 'few tracked', 'tracked ratio', 'translation', 'rotation', 'weak klt'
    keyframe_reasons: dict[str, int] = field(default_factory=dict)

    def add(self, stage: str, seconds: float) -> None:
        self.stage_s[stage] = self.stage_s.get(stage, 0.0) + seconds


class KeyframeBudget:
    """How much a background keyframe may cost, from how far the frame path falls behind: the share of frames
    missing between the frames it gets (by their stamps and ``rig.rate_hz``) over the last ``WINDOW_S``, judged once
    a whole window has been seen (the first frame builds the first keyframe in line: the frames it makes miss are
    no load).

    level 0 (share under ``RAISE[0]``): as configured. Level 1: ALIKED at ``SCALE[1]`` of its configured scale.
    Level 2 (share over ``RAISE[1]``): ALIKED at ``SCALE[2]``, and keyframes made at ``SPACING[2]`` times the
    configured distance and rotation. Down one level for every ``CALM_S`` that the share stays under ``LOWER``.
    """

    WINDOW_S = 3.0
    CALM_S = 1.0
    RAISE = (0.10, 0.30)
    LOWER = 0.03
    SCALE = (1.0, 0.8, 0.6)
    SPACING = (1.0, 1.0, 1.5)

    def __init__(self, rate_hz: float, detect_scale: float) -> None:
        self.rate_hz = rate_hz
        self.detect_scale = detect_scale
        self.level = 0
        self.share = 0.0
        self._frames: collections.deque[tuple[float, int]] = collections.deque()  # (stamp s, frames missing before)
        self._first: Optional[float] = None
        self._calm_since: Optional[float] = None
        self.changes = 0

    def observe(self, stamp_ns: int, gap_s: float) -> None:
        """A frame that reached the tracker ``gap_s`` after the previous one."""
        t = stamp_ns / 1e9
        self._first = t if self._first is None else self._first
        self._frames.append((t, max(0, int(round(gap_s * self.rate_hz)) - 1)))
        while self._frames and self._frames[0][0] < t - self.WINDOW_S:
            self._frames.popleft()
        missing = sum(m for _, m in self._frames)
        self.share = missing / (missing + len(self._frames))
        if t - self._first < self.WINDOW_S:
            return
        level = 2 if self.share > self.RAISE[1] else 1 if self.share > self.RAISE[0] else 0
        if level > self.level:
            self.level, self._calm_since = level, None
            self.changes += 1
        elif self.level and self.share < self.LOWER:
            self._calm_since = t if self._calm_since is None else self._calm_since
            if t - self._calm_since >= self.CALM_S:
                self.level, self._calm_since = self.level - 1, t
                self.changes += 1
        else:
            self._calm_since = None

    def aliked_scale(self) -> float:
        return max(0.25, self.detect_scale * self.SCALE[self.level])

    def spacing(self) -> float:
        return self.SPACING[self.level]

    def reasons(self) -> list[str]:
        if not self.level:
            return []
        return [f"keyframes cut back: level {self.level} (ALIKED at scale {self.aliked_scale():.2f}"
                f"{', keyframes %.1fx farther apart' % self.spacing() if self.spacing() > 1 else ''})"
                f": {100 * self.share:.0f} % of frames missed in the last {self.WINDOW_S:g} s"]


def _lower_thread_priority() -> None:
    """Run the keyframe worker at nice +10 (Linux: per thread), so that the frame-rate path and the
    transport get the cores first; where that is not allowed it simply keeps the normal priority."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)
    except (AttributeError, OSError):
        pass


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
                 matcher: Optional[LightGlueMatcher] = None, initial_pose: np.ndarray = np.eye(4),
                 keyframe_sink: Optional[Callable[[KeyframeRecord], None]] = None) -> None:
        """calibration: the rectified rig of the frames (default: the config's ``rig``); the other parts are built
        from the config unless given (tests and the onboard process share loaded models this way).
        keyframe_sink: called in the frame's thread with the :class:`KeyframeRecord` of every keyframe with dense depth
        as it becomes the current one (with ALIKED's descriptor map); it must not block."""
        calibration = calibration or cfg.rig.calibration
        self.cfg = cfg
        self.intrinsics = calibration.intrinsics
        self.stereo = stereo or make_stereo_depth(cfg.stereo, calibration,
                                                  config_dir=None if cfg.source is None else cfg.resolve_path("."))
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="odometry-keyframe",
                                            initializer=_lower_thread_priority)
        models = REPO_MODELS if cfg.features.models_dir is None else cfg.resolve_path(cfg.features.models_dir)
        # The models are loaded in the keyframe worker: onnxruntime's own threads, created with a session,
        # inherit the creating thread's (lowered) priority, so that the networks yield to the frame-rate path.
        self.extractor, self.matcher = self._executor.submit(
            lambda: (extractor or AlikedExtractor(cfg.features, models),
                     matcher or LightGlueMatcher(cfg.features, models))).result()
        self.klt = KltTracker(window=cfg.odometry.klt_window_px)
        self.stereo_klt = KltTracker(**STEREO_KLT)  # sparse stereo depth of new corners and ORB points
        o = cfg.odometry
        # the never-waiting tracker's mode for scenes where KLT keeps few points (inline keyframes make a keyframe)
        self.orb = OrbMatcher(o.orb_features, o.orb_radius_px) if o.async_keyframes and o.orb_tracking else None
        self._orb_points: Optional[_OrbPoints] = None  # set while the tracker is in its ORB mode
        self.initial_pose = np.asarray(initial_pose, dtype=np.float64)
        self.reset_counter = 0
        self.keyframe_sink = keyframe_sink
        self.stats = OdometryStats()
        self._keyframe: Optional[_Keyframe] = None
        self._track: Optional[_Track] = None
        self._last: Optional[np.ndarray] = None  # T_world_cam of the previous frame
        self._last_stamp_ns = 0
        self._gap_s = 0.0  # time from the previous frame to the one in work
        self._velocity = np.zeros(6)  # se(3) twist per second of the last step, camera frame (constant velocity)
        self._background: Optional[Future] = None  # a keyframe being built (async_keyframes)
        self._background_generation = 0  # the generation it was started in (a loss starts a new one)
        self._generation = 0
        self._stats_lock = threading.Lock()
        self.budget = KeyframeBudget(cfg.rig.rate_hz, cfg.features.detect_scale)
        # the last frames posed (stamp_ns, gray, T_world_cam): a keyframe adopted late is tracked through them
        self._recent: collections.deque = collections.deque(maxlen=int(np.ceil(RECENT_FRAMES_S * cfg.rig.rate_hz)))
        self._recent_lock = threading.Lock()  # the frame path appends, the keyframe worker reads
        self._calibration = calibration

    # -- public -------------------------------------------------------------------------------
    def process(self, frame: StereoFrame) -> OdometryResult:
        """Estimate the pose of ``frame`` (frames must come in time order)."""
        start = time.perf_counter()
        gray = to_gray(frame.left)
        self.stats.frames += 1
        if self._keyframe is None:
            if self.cfg.odometry.async_keyframes:  # not waiting for the networks: the next frames come meanwhile
                # the dense stereo depth (tens of ms) starts each corner's stereo search: no tracked points to
                # start it from
                # (KLT first: ORB, ~35 ms a frame, only if KLT is weak)
                self._anchor_at_corners(frame, gray, self.initial_pose, None, "init", orb=False,
                                        depth=self._depth(frame))
            else:
                self._make_keyframe(frame, gray, self.initial_pose)
            return self._result(frame, self.initial_pose, 1.0, "init", True, len(self._keyframe.points), start)
        self._adopt_background_keyframe(wait=False)
        kf = self._keyframe
        self._gap_s = max(frame.stamp_ns - self._last_stamp_ns, 0) / 1e9
        self.budget.observe(frame.stamp_ns, self._gap_s)
        guess = self._last @ se3_exp(self._velocity * min(self._gap_s, MAX_EXTRAPOLATION_S))
        klt, tracked = self._track_frame(gray, inverse(kf.T_world_cam) @ guess)
        if not self.cfg.odometry.async_keyframes:
            return self._track_inline(frame, gray, guess, klt, tracked, start)
        result = self._track_never_waiting(frame, gray, guess, klt, tracked, start)
        if result.posed:
            with self._recent_lock:
                self._recent.append((frame.stamp_ns, gray, result.T_world_cam))
        return result

    def degraded(self) -> list[str]:
        """Why the odometry runs degraded now (empty when it does not): see :class:`KeyframeBudget`."""
        return self.budget.reasons()

    def _track_never_waiting(self, frame: StereoFrame, gray: np.ndarray, guess: np.ndarray,
                             klt: Optional[PriorPose], tracked: int, start: float) -> OdometryResult:
        """``async_keyframes``: the frame's pose from KLT, or ORB in scenes where KLT keeps few points (no network, no
        dense depth, no wait); a keyframe due is started in the background, thinning tracks get corners."""
        kf = self._keyframe
        T_kf_guess = inverse(kf.T_world_cam) @ guess
        orb_mode = self._orb_points is not None
        if orb_mode and not self._strong(klt, tracked):
            klt, tracked = self._timed("orb", self._track_orb, frame, gray, T_kf_guess)
        elif orb_mode:
            self._orb_points = None  # a keyframe just adopted tracks well with KLT: back to it
        if klt is None or not self._acceptable(klt):
            # the frame-to-frame chain lost its points: straight from the keyframe image, searched from the guess
            klt, tracked = self._track_frame(gray, T_kf_guess, from_keyframe=True)
            if klt is None or not self._acceptable(klt):
                return self._reanchor(frame, gray, guess, start, lost=self._gap_s > self.cfg.odometry.max_untracked_s)
        T_world_cam = kf.T_world_cam @ klt.T_kf_cur
        reason = "weak klt" if klt.inliers < self.cfg.prior_pose.min_inliers else \
            self._keyframe_reason(klt.T_kf_cur, self._keyframe_points_tracked(), self.budget.spacing())
        started = reason is not None and self._background is None
        if started:
            self._count_reason(reason)
            self._start_background_keyframe(frame, gray, kf, T_world_cam, reason)
        if self._orb_points is None and tracked < self.cfg.odometry.tracker_min_points:
            self._timed("corners", self._add_corners, frame, gray, klt.T_kf_cur)
            if self.orb is not None and not self._strong(klt, len(self._track.ids)):
                self._timed("orb", self._start_orb_mode, frame, gray, klt.T_kf_cur)
        return self._result(frame, T_world_cam, klt.quality, "klt", started, klt.inliers, start, tracked)

    def _strong(self, prior: Optional[PriorPose], tracked: int) -> bool:
        """A KLT result the tracker can go on with alone: enough points and PnP inliers, an acceptable pose."""
        return prior is not None and tracked >= self.cfg.odometry.tracker_min_points and \
            prior.inliers >= self.cfg.prior_pose.min_inliers and self._acceptable(prior)

    def _orb_points_of(self, frame: StereoFrame, gray: np.ndarray, T_kf_cur: np.ndarray, uv: np.ndarray,
                       desc: np.ndarray) -> _OrbPoints:
        """ORB keypoints (uv, desc) of this frame with a sparse stereo depth, as points in the keyframe frame."""
        depth = sparse_stereo_depth(gray, to_gray(frame.right), uv, self._calibration,
                                    self.cfg.odometry.max_point_depth_m, self._median_disparity(T_kf_cur), self.stereo_klt)
        keep = depth > 0
        p_cur = self.intrinsics.unproject(uv[keep].astype(np.float64), depth[keep])
        return _OrbPoints(transform_points(T_kf_cur, p_cur), uv[keep], desc[keep])

    def _start_orb_mode(self, frame: StereoFrame, gray: np.ndarray, T_kf_cur: np.ndarray) -> None:
        uv, desc = self.orb.detect(gray)
        n = self.cfg.odometry.orb_points
        self._orb_points = self._orb_points_of(frame, gray, T_kf_cur, uv[:n], desc[:n])

    def _track_orb(self, frame: StereoFrame, gray: np.ndarray, T_kf_guess: np.ndarray) -> tuple[Optional[PriorPose], int]:
        """ORB mode: the previous frame's ORB points matched into this frame near their projection under the guess,
        PnP against their keyframe-frame 3D points; the inliers and this frame's other keypoints (with a sparse
        stereo depth) are the points for the next frame."""
        prev = self._orb_points
        uv, desc = self.orb.detect(gray)
        predicted = self._projected(prev.points, T_kf_guess, None)
        rows_prev, rows_cur = self.orb.match(prev.desc, predicted, uv, desc)
        prior = solve_pnp(prev.points[rows_prev], uv[rows_cur], self.intrinsics, self.cfg.prior_pose)
        if prior is None or prior.inliers < self.cfg.prior_pose.min_inliers:  # a bad guess (a jump): search wider
            wide = self.orb.match(prev.desc, predicted, uv, desc, widen=ORB_WIDER_SEARCH)
            wide_prior = solve_pnp(prev.points[wide[0]], uv[wide[1]], self.intrinsics, self.cfg.prior_pose)
            if wide_prior is not None and (prior is None or wide_prior.inliers > prior.inliers):
                (rows_prev, rows_cur), prior = wide, wide_prior
        if prior is None:  # the points stay for the next frame
            return None, 0
        inl = self._inliers(prev.points[rows_prev], uv[rows_cur], prior.T_kf_cur)
        rows_prev, rows_cur = rows_prev[inl], rows_cur[inl]
        room = max(0, self.cfg.odometry.orb_points - len(rows_cur))  # the strongest unmatched keypoints fill it
        fresh = np.setdiff1d(np.arange(len(uv)), rows_cur)[:room]
        new = self._orb_points_of(frame, gray, prior.T_kf_cur, uv[fresh], desc[fresh])
        self._orb_points = _OrbPoints(np.vstack([prev.points[rows_prev], new.points]),
                                      np.vstack([uv[rows_cur], new.uv]), np.vstack([desc[rows_cur], new.desc]))
        return prior, int(len(rows_prev))

    def _median_disparity(self, T_kf_cur: np.ndarray, depth_hint_m: Optional[float] = None) -> float:
        """Where a sparse stereo search starts: the disparity of the tracked points' median depth in this frame."""
        T_cur_kf = inverse(T_kf_cur)
        points = self._orb_points.points if self._orb_points is not None else self._keyframe.points[self._track.ids]
        z = transform_points(T_cur_kf, points)[:, 2]
        z = np.median(z[z > 0]) if (z > 0).any() else depth_hint_m
        return self.intrinsics.fx * self._calibration.baseline_m / float(z) if z else 0.0

    def _track_inline(self, frame: StereoFrame, gray: np.ndarray, guess: np.ndarray, klt: Optional[PriorPose],
                      tracked: int, start: float) -> OdometryResult:
        """Keyframes made in this call (``async_keyframes: false``)."""
        kf = self._keyframe
        klt_ok = klt is not None and self._acceptable(klt)
        klt_pose = kf.T_world_cam @ klt.T_kf_cur if klt_ok else None
        if klt_ok and klt.inliers >= self.cfg.prior_pose.min_inliers:
            reason = self._keyframe_reason(klt.T_kf_cur, tracked)
            if reason is None:
                return self._result(frame, klt_pose, klt.quality, "klt", False, klt.inliers, start, tracked)
        else:
            reason = "weak klt"
        self._count_reason(reason)
        # a keyframe now: LightGlue + PnP against the keyframe, else the KLT pose, else GICP, else lost
        features = self._timed("aliked", self.extractor.extract, frame.left,
                               with_descriptor_map=self.keyframe_sink is not None)
        depth = self._depth(frame)
        candidates = []  # (T_world_cam, PriorPose) in order of preference
        lg = self._lightglue_pnp(kf, features)
        if lg is not None and lg.inliers >= self.cfg.prior_pose.min_inliers:
            candidates.append((kf.T_world_cam @ lg.T_kf_cur, lg))
        if klt_ok:
            candidates.append((klt_pose, klt))  # PnP on few points beats GICP along a street (GICP slides)
        if lg is not None and lg.inliers >= 12:
            candidates.append((kf.T_world_cam @ lg.T_kf_cur, lg))
        if not candidates:  # the weak LightGlue pose or GICP of the depth, whichever is better (one decision)
            gicp = self._timed("gicp", register_depth, kf.depth, depth, self.intrinsics,
                               inverse(kf.T_world_cam) @ guess, self.cfg.prior_pose)
            best = better_prior(lg, gicp, self.cfg.prior_pose)
            candidates += [(kf.T_world_cam @ p.T_kf_cur, p) for p in (best, lg) if p is not None]
        chosen = next(((T, p) for T, p in candidates if p.quality >= self.cfg.odometry.min_quality
                       and not self._jumped(T)), None)
        if chosen is None:
            return self._reinitialise(frame, gray, guess, start, features, depth)
        T_world_cam, prior = chosen
        self.stats.gicp += prior.method == "gicp"
        self._make_keyframe(frame, gray, T_world_cam, features=features, depth=depth)
        method = "gicp" if prior.method == "gicp" else ("klt" if prior is klt else "keyframe")
        return self._result(frame, T_world_cam, prior.quality, method, True, prior.inliers, start, tracked)

    def close(self) -> None:
        """Finish a keyframe being built in the background and stop its worker."""
        self._adopt_background_keyframe(wait=True)
        self._executor.shutdown(wait=True)

    # -- steps --------------------------------------------------------------------------------
    def _timed(self, stage: str, fn, *args, **kwargs):
        t = time.perf_counter()
        out = fn(*args, **kwargs)
        with self._stats_lock:
            self.stats.add(stage, time.perf_counter() - t)
        return out

    def _start_background_keyframe(self, frame: StereoFrame, gray: np.ndarray, kf: _Keyframe,
                                   T_world_klt: np.ndarray, reason: str) -> None:
        self._background_generation = self._generation
        # LightGlue poses a keyframe only where the tracker's own pose is weak: where both have points, the tracker's
        # PnP on sub-pixel KLT tracks against the same keyframe is the better one (drone flight, quiet: ATE
        # 0.009-0.012 m against 0.015-0.028 m with LightGlue poses for every keyframe)
        self._background = self._executor.submit(self._background_keyframe, frame, gray, kf, T_world_klt, reason,
                                                 self.budget.aliked_scale(), reason == "weak klt")

    def _background_keyframe(self, frame: StereoFrame, gray: np.ndarray, kf: _Keyframe, T_world_klt: np.ndarray,
                             reason: str, scale: float,
                             lightglue: bool) -> tuple[_Keyframe, np.ndarray, int, _Track, int]:
        """Worker thread: the keyframe of ``frame`` (ALIKED at ``scale``), posed by LightGlue + PnP against ``kf`` when
        ``lightglue`` (the tracker's pose was weak) and that is strong and agrees with the tracker's pose
        ``T_world_klt``, else at that pose.
        The keyframe's points are then KLT-tracked through the frames posed meanwhile (:meth:`_catch_up`), here and
        not in the frame path: through eight frames at 640x480 that took 65-150 ms, a pose that late.
        Returns the keyframe, ``T_world_klt``, the frame's stamp, its tracks and the stamp of the frame they reached."""
        features = self._timed("aliked", self.extractor.extract, frame.left,
                               with_descriptor_map=self.keyframe_sink is not None, scale=scale)
        depth = self._depth(frame)
        T = T_world_klt
        if lightglue and len(kf.features):
            lg = self._lightglue_pnp(kf, features)
            if lg is not None and lg.inliers >= self.cfg.prior_pose.min_inliers and \
                    lg.quality >= self.cfg.odometry.min_quality:
                T_lg = kf.T_world_cam @ lg.T_kf_cur
                if np.linalg.norm(T_lg[:3, 3] - T_world_klt[:3, 3]) < self.cfg.odometry.max_step_m:
                    T = T_lg
        keyframe = self._new_keyframe(frame, gray, T, features, depth)
        track = _Track(keyframe.image, np.arange(len(keyframe.points)), keyframe.uv.astype(np.float32))
        reached_ns = frame.stamp_ns
        for _ in range(CATCH_UP_PASSES):  # frames keep coming while it catches up
            track, caught_ns = self._catch_up(keyframe, T_world_klt, track, reached_ns)
            if caught_ns == reached_ns:
                break
            reached_ns = caught_ns
        return keyframe, T_world_klt, frame.stamp_ns, track, reached_ns

    def _adopt_background_keyframe(self, wait: bool) -> bool:
        """Make the keyframe built in the background the current one (once it is ready, or waiting for it), unless it
        was built so long ago that fewer of its points reach this frame than the old keyframe's still tracked."""
        job = self._background
        if job is None or not (wait or job.done()):
            return False
        self._background = None
        try:
            keyframe, T_world_tracked, stamp_ns, track, reached_ns = job.result()
        except Exception as e:  # a failed background keyframe is dropped: tracking goes on with the old one
            log.warning("odometry: building a keyframe failed: %s", e)
            return False
        if self._background_generation != self._generation:  # started before a loss: its pose chain is gone
            return False
        track, _ = self._catch_up(keyframe, T_world_tracked, track, reached_ns)  # the frames since the worker's last
        o = self.cfg.odometry
        if self._orb_points is None and len(track.ids) < min(o.tracker_min_points, len(self._track.ids)):
            # built too long ago: fewer of its points reach this frame than the old keyframe still tracks
            self.stats.keyframes_dropped += 1
            return False
        if self._orb_points is not None:
            # ORB mode goes on from the new keyframe (unless KLT tracks it well): its points keep where they were seen
            # from the keyframe's frame as the tracker posed it, and so move with the keyframe's LightGlue pose
            T_new_old = inverse(T_world_tracked) @ self._keyframe.T_world_cam
            orb = self._orb_points
            self._orb_points = _OrbPoints(transform_points(T_new_old, orb.points), orb.uv, orb.desc)
        self._keyframe = keyframe
        self._track = track
        self.stats.keyframes += 1
        self._emit(keyframe)
        return True

    def _catch_up(self, keyframe: _Keyframe, T_world_tracked: np.ndarray, track: _Track,
                  reached_ns: int) -> tuple[_Track, int]:
        """The tracks of a keyframe adopted after frames went on: ``track`` (its points, where the frame of stamp
        ``reached_ns`` saw them) KLT-tracked on through (at most ``CATCH_UP_STEPS`` of) the frames posed since, each
        search started at the points' projection under that frame's pose relative to the keyframe's frame as the
        tracker posed it (``T_world_tracked``): one long jump from an old image loses the points a few short steps
        keep. Returns the tracks and the stamp of the last frame they reached."""
        with self._recent_lock:
            later = [r for r in self._recent if r[0] > reached_ns]
        if not later:
            return track, reached_ns
        steps = [later[i] for i in np.unique(np.linspace(0, len(later) - 1, min(CATCH_UP_STEPS, len(later))).astype(int))]
        T_kf_world = inverse(T_world_tracked)
        for _, image, T_world_cam in steps:
            guess = self._projected(keyframe.points[track.ids], T_kf_world @ T_world_cam, track.uv)
            tracks = self._timed("klt", self.klt.track, track.image, track.uv, image, guess)
            track = _Track(image, track.ids[tracks.ok], tracks.uv[tracks.ok])
        return track, steps[-1][0]

    def _depth(self, frame: StereoFrame) -> np.ndarray:
        return self._timed("depth", self.stereo.compute, frame.left, frame.right).depth

    def _track_frame(self, gray: np.ndarray, T_kf_guess: np.ndarray,
                     from_keyframe: bool = False) -> tuple[Optional[PriorPose], int]:
        """KLT of the keyframe points from the previous frame (``from_keyframe``: the keyframe's keypoints from its own
        image; the search starts at their projection under the constant-velocity guess) + PnP against the keyframe.
        Keeps the PnP inliers as the tracks."""
        kf, track = self._keyframe, self._track
        if from_keyframe:
            track = _Track(kf.image, np.arange(len(kf.uv)), kf.uv.astype(np.float32))
        uv_guess = self._projected(kf.points[track.ids], T_kf_guess, track.uv)
        tracks = self._timed("klt", self.klt.track, track.image, track.uv, gray, uv_guess)
        ids, uv = track.ids[tracks.ok], tracks.uv[tracks.ok]
        prior = self._timed("pnp", solve_pnp, kf.points[ids], uv, self.intrinsics, self.cfg.prior_pose)
        if prior is None:
            self._track = _Track(gray, ids, uv)
            return None, len(ids)
        keep = self._inliers(kf.points[ids], uv, prior.T_kf_cur)
        self._track = _Track(gray, ids[keep], uv[keep])
        return prior, int(keep.sum())

    def _projected(self, points_kf: np.ndarray, T_kf_cam: np.ndarray, fallback: Optional[np.ndarray]) -> np.ndarray:
        """Pixels (N, 2) float32 of keyframe-frame points (N, 3) seen by a camera at ``T_kf_cam``; where a point is
        behind it (or within 10 cm), ``fallback``'s row, or NaN without one."""
        p = transform_points(inverse(T_kf_cam), points_kf)
        uv = np.full((len(p), 2), np.nan, np.float32) if fallback is None else np.array(fallback, np.float32)
        in_front = p[:, 2] > 0.1
        uv[in_front] = self.intrinsics.project(p[in_front])
        return uv

    def _inliers(self, points_kf: np.ndarray, uv: np.ndarray, T_kf_cur: np.ndarray) -> np.ndarray:
        """(N,) bool: keyframe-frame points that reproject within twice the RANSAC threshold of their pixels (N, 2) in
        a camera at ``T_kf_cur``."""
        p = transform_points(inverse(T_kf_cur), points_kf)
        with np.errstate(divide="ignore", invalid="ignore"):
            err = np.linalg.norm(self.intrinsics.project(p) - uv, axis=1)
        return (p[:, 2] > 0) & (err < 2 * self.cfg.prior_pose.reprojection_px)

    def _acceptable(self, prior: PriorPose) -> bool:
        """A usable relative pose: quality over ``min_quality`` and no jump from the previous frame."""
        return prior.quality >= self.cfg.odometry.min_quality and not self._jumped(self._keyframe.T_world_cam
                                                                                    @ prior.T_kf_cur)

    def _keyframe_reason(self, T_kf_cur: np.ndarray, tracked: int, spacing: float = 1.0) -> Optional[str]:
        """Why the frame at ``T_kf_cur`` (from the keyframe) with ``tracked`` of the keyframe's keypoints needs a
        keyframe; None if not. spacing: the distance and rotation thresholds times this."""
        o = self.cfg.odometry
        if tracked < o.min_tracked:
            return "few tracked"
        if tracked < o.min_tracked_ratio * len(self._keyframe.uv):
            return "tracked ratio"
        if np.linalg.norm(T_kf_cur[:3, 3]) > o.max_translation_m * spacing:
            return "translation"
        if rotation_angle_deg(T_kf_cur[:3, :3]) > o.max_rotation_deg * spacing:
            return "rotation"
        return None

    def _keyframe_points_tracked(self) -> int:
        """How many of the keyframe's own keypoints (not the corners added since) are still tracked."""
        return int((self._track.ids < len(self._keyframe.uv)).sum())

    def _add_corners(self, frame: StereoFrame, gray: np.ndarray, T_kf_cur: np.ndarray,
                     depth_hint_m: Optional[float] = None, dense_depth: Optional[np.ndarray] = None) -> None:
        """Shi-Tomasi corners of this frame away from the tracked points, with a sparse stereo depth (searched from the
        tracked points' median depth, else ``depth_hint_m``; from each corner's own in ``dense_depth`` (H, W) m where
        given), added to the keyframe's points (moved into its frame by ``T_kf_cur``) and to the tracks."""
        o = self.cfg.odometry
        kf, track = self._keyframe, self._track
        mask = np.full(gray.shape, 255, np.uint8)
        for u, v in np.rint(track.uv).astype(int):
            cv2.circle(mask, (int(u), int(v)), o.corner_spacing_px, 0, -1)
        corners = cv2.goodFeaturesToTrack(gray, o.tracker_new_corners, 0.01, o.corner_spacing_px, mask=mask,
                                          blockSize=7)
        if corners is None:
            return
        uv = corners.reshape(-1, 2).astype(np.float32)
        guess = self._median_disparity(T_kf_cur, depth_hint_m)
        if dense_depth is not None:  # each corner's search starts at its dense disparity
            d = _depth_at(dense_depth, uv)
            guess = np.where(d > 0, self.intrinsics.fx * self._calibration.baseline_m / np.maximum(d, 1e-6), guess)
        depth = sparse_stereo_depth(gray, to_gray(frame.right), uv, self._calibration,
                                    self.cfg.odometry.max_point_depth_m, guess, self.stereo_klt)
        keep = depth > 0
        if not keep.any():
            return
        p_cur = self.intrinsics.unproject(uv[keep].astype(np.float64), depth[keep])
        ids = len(kf.points) + np.arange(len(p_cur))
        kf.points = np.vstack([kf.points, transform_points(T_kf_cur, p_cur)])
        self._track = _Track(gray, np.concatenate([track.ids, ids]), np.vstack([track.uv, uv[keep]]))

    def _count_reason(self, reason: str) -> None:
        with self._stats_lock:
            self.stats.keyframe_reasons[reason] = self.stats.keyframe_reasons.get(reason, 0) + 1

    def _jumped(self, T_world_cam: np.ndarray) -> bool:
        """Whether ``T_world_cam`` is farther from the previous frame than ``max_step_m`` per frame interval of the
        rig (``rig.rate_hz``): after frames dropped upstream the allowed step grows with the gap."""
        intervals = max(1.0, self._gap_s * self.cfg.rig.rate_hz)
        step = float(np.linalg.norm(T_world_cam[:3, 3] - self._last[:3, 3]))
        return step > self.cfg.odometry.max_step_m * intervals

    def _lightglue_pnp(self, kf: _Keyframe, features: Features) -> Optional[PriorPose]:
        """LightGlue of ``features`` against the keyframe's keypoints with depth (only those can pose the frame,
        and fewer keypoints make LightGlue cheaper), PnP on the matches."""
        # the keyframe's first len(features) points are its keypoints' (corners the tracker added follow them)
        return self._timed("lightglue", relative_pose, self.matcher, kf.features, kf.points[:len(kf.features)],
                           features, self.intrinsics, self.cfg.prior_pose).prior

    def _new_keyframe(self, frame: StereoFrame, gray: np.ndarray, T_world_cam: np.ndarray, features: Features,
                      depth: np.ndarray) -> _Keyframe:
        """A keyframe: its features with stereo depth lifted to 3D in its camera frame (and its record, with a sink)."""
        d = _depth_at(depth, features.keypoints)
        rows = np.nonzero((d > 0) & (d < self.cfg.odometry.max_point_depth_m))[0]
        uv = features.keypoints[rows].astype(np.float64)
        points = self.intrinsics.unproject(uv, d[rows])
        kept = features.select(rows)
        record = None
        if self.keyframe_sink is not None:
            record = KeyframeRecord(frame.index, frame.stamp_ns, self.reset_counter, T_world_cam.copy(),
                                    np.asarray(frame.left, np.uint8), depth.astype(np.float32, copy=False), kept,
                                    points.copy())
        return _Keyframe(gray, T_world_cam, depth, kept, points, uv, record)

    def _emit(self, keyframe: _Keyframe) -> None:
        if self.keyframe_sink is not None and keyframe.record is not None:
            self.keyframe_sink(keyframe.record)

    def _make_keyframe(self, frame: StereoFrame, gray: np.ndarray, T_world_cam: np.ndarray,
                       features: Optional[Features] = None, depth: Optional[np.ndarray] = None) -> None:
        features = features if features is not None else self._timed("aliked", self.extractor.extract, frame.left,
                                                                     with_descriptor_map=self.keyframe_sink is not None)
        depth = depth if depth is not None else self._depth(frame)
        self._keyframe = self._new_keyframe(frame, gray, T_world_cam, features, depth)
        self._track = _Track(gray, np.arange(len(self._keyframe.points)), self._keyframe.uv.astype(np.float32))
        self.stats.keyframes += 1
        self._emit(self._keyframe)

    def _reinitialise(self, frame: StereoFrame, gray: np.ndarray, guess: np.ndarray, start: float,
                      features: Features, depth: np.ndarray) -> OdometryResult:
        """Tracking lost: a new keyframe at the constant-velocity guess, counted in ``reset_counter``."""
        self.reset_counter += 1
        self._make_keyframe(frame, gray, guess, features=features, depth=depth)
        return self._result(frame, guess, -1.0, "lost", True, 0, start)

    def _reanchor(self, frame: StereoFrame, gray: np.ndarray, guess: np.ndarray, start: float,
                  lost: bool) -> OdometryResult:
        """No pose could be measured: a keyframe of this frame's corners (and ORB points) with sparse stereo depth at
        the constant-velocity guess, and its learned keyframe started in the background. The frame itself gets no
        pose ('untracked': the guess is not a measurement) and the estimate does not jump, so this is no reset;
        ``lost`` (no pose for longer than ``max_untracked_s``) makes it one: counted in ``reset_counter``, the pose
        sent with quality -1."""
        self.reset_counter += lost
        self._generation += 1  # a keyframe still being built belongs to the chain given up
        previous = self._keyframe
        self._anchor_at_corners(frame, gray, guess,
                                float(np.median(previous.points[:, 2])) if len(previous.points) else None, "lost",
                                orb=True)
        if lost:
            return self._result(frame, guess, -1.0, "lost", True, 0, start)
        return self._result(frame, guess, 0.0, "untracked", True, 0, start)

    def _anchor_at_corners(self, frame: StereoFrame, gray: np.ndarray, T_world_cam: np.ndarray,
                           depth_hint_m: Optional[float], reason: str, orb: bool,
                           depth: Optional[np.ndarray] = None) -> None:
        """A keyframe at ``T_world_cam`` of this frame's corners (and ORB points, with ``orb``) with sparse stereo
        depth (searched from ``depth_hint_m``, or for each corner from the dense ``depth`` where given), its learned
        keyframe started in the background: tens of milliseconds, where the learned one takes hundreds (ALIKED and
        dense depth), while the next frames come and would go unposed."""
        no_keypoints = Features(np.zeros((0, 2), np.float32), np.zeros(0, np.float32), np.zeros((0, 0), np.float32),
                                (gray.shape[1], gray.shape[0]))  # corners only: nothing for LightGlue
        self._keyframe = _Keyframe(gray, T_world_cam, None, no_keypoints, np.zeros((0, 3)), np.zeros((0, 2)))
        self._track = _Track(gray, np.zeros(0, int), np.zeros((0, 2), np.float32))
        self._orb_points = None
        self._timed("corners", self._add_corners, frame, gray, np.eye(4), depth_hint_m, depth)
        if orb and self.orb is not None:
            self._timed("orb", self._start_orb_mode, frame, gray, np.eye(4))
        self._background = None
        self._start_background_keyframe(frame, gray, self._keyframe, T_world_cam, reason)

    def _result(self, frame: StereoFrame, T_world_cam: np.ndarray, quality: float, method: str,
                is_keyframe: bool, inliers: int, start: float, tracked: Optional[int] = None) -> OdometryResult:
        if method != "untracked":  # an untracked frame leaves the motion model at the last pose
            if self._last is not None and method != "lost":
                dt = (frame.stamp_ns - self._last_stamp_ns) / 1e9
                if dt > 0:
                    self._velocity = se3_log(inverse(self._last) @ T_world_cam) / dt
            self._last, self._last_stamp_ns = T_world_cam, frame.stamp_ns
        tracked = len(self._track.ids) if tracked is None else tracked
        latency = time.perf_counter() - start
        return OdometryResult(frame.index, frame.stamp_ns, T_world_cam.copy(), float(quality), method, is_keyframe,
                              int(inliers), int(tracked), self.reset_counter, latency)
