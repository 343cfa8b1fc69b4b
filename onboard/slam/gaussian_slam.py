"""Tracking and mapping of the mapping keyframes, one after the other (the work of the mapping process).

For each mapping keyframe (a :class:`KeyframeRecord` with its odometry pose):

1. the prior: the previous mapping keyframe's tracked pose moved by the odometry's motion since it (the first
   keyframe: its odometry pose, which fixes the map's world frame to the odometry's);
2. the warp terms: LightGlue matches of its ALIKED keypoints to the previous mapping keyframe's, those keypoints
   lifted with their stereo depth (``tracking.warp_lift``; or with the map's depth rendered at the previous pose);
   none when the map holds more than ``tracking.revisit_share`` of the view from an earlier pass over the same
   ground (``onboard.tracking.revisit``): such a keyframe is tracked by the render loss alone;
3. tracking (``onboard.tracking.gs_tracker``) from the prior; a rejected result leaves the prior;
4. mapping (``onboard.mapping.mapper``) at the pose kept.

The correction it gives the frame-rate stream is ``T_tracked @ inv(T_odometry)`` of the keyframe: frames after it are
chained from the corrected pose.

Continuous submaps (the paper's): the map is the active submap only. When the trajectory inside it exceeds
``submap.length_m`` it is closed (handed to ``on_submap``: the store writes it) and a new one starts from the same
keyframe, seeded again from it, so that neighbouring submaps share their boundary keyframe.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np
import torch

from ..config import Config
from ..frontend.features import Features, LightGlueMatcher
from ..frontend.keyframe_record import KeyframeRecord
from ..geometry.camera import PinholeIntrinsics
from ..geometry.se3 import inverse
from ..mapping.mapper import GaussianMapper, MappingStep
from ..mapping.view import MappingView
from ..submap.format import Submap, encode_image
from ..submap.keyframes import KeyframeDatabase, KeyframeEntry
from ..tracking.gs_tracker import TrackingResult, WarpTerms, track, warp_terms
from ..tracking.revisit import earlier_pass_keyframes, earlier_pass_share
from .budget import TimeBudget

log = logging.getLogger(__name__)

NO_TIME = "no time to track"  # the reason of a keyframe mapped but not tracked: its time budget held only the mapping


@dataclass(frozen=True)
class KeyframeOutcome:
    """What the Gaussian SLAM made of one mapping keyframe. T_odometry: its odometry pose; T_prior: where tracking
    started; T_world_cam: the pose kept (tracked, or the prior when tracking was rejected or skipped); skipped: the
    keyframe could not be used (no valid depth...; ``reason`` says why); matches: LightGlue matches used by L_warp;
    tracking_iterations / mapping_iterations: the steps each ran; revisit_share: the share of its view the map held from
    an earlier pass (``onboard.tracking.revisit``; over ``tracking.revisit_share``: tracked by the render loss
    alone)."""

    index: int
    stamp_ns: int
    T_odometry: np.ndarray
    T_prior: np.ndarray
    T_world_cam: np.ndarray
    tracked: bool
    skipped: bool
    reason: str
    matches: int
    gaussians: int
    seeded: int
    timings_s: dict = field(default_factory=dict)
    tracking_iterations: int = 0
    submap_id: int = 0
    closed_submap: bool = False
    mapping_iterations: int = 0
    revisit_share: float = 0.0

    def to_json(self) -> dict:
        return {"index": self.index, "stamp_ns": self.stamp_ns, "T_odometry": self.T_odometry.tolist(),
                "T_prior": self.T_prior.tolist(), "T_world_cam": self.T_world_cam.tolist(), "tracked": self.tracked,
                "skipped": self.skipped, "reason": self.reason, "matches": self.matches, "gaussians": self.gaussians,
                "seeded": self.seeded, "timings_s": self.timings_s, "tracking_iterations": self.tracking_iterations,
                "submap_id": self.submap_id, "closed_submap": self.closed_submap,
                "mapping_iterations": self.mapping_iterations, "revisit_share": self.revisit_share}

    @classmethod
    def from_json(cls, d: dict) -> "KeyframeOutcome":
        """Inverse of :meth:`to_json` (a message of the mapping process); KeyError / ValueError when malformed."""
        poses = {k: np.array(d[k], np.float64).reshape(4, 4) for k in ("T_odometry", "T_prior", "T_world_cam")}
        return cls(int(d["index"]), int(d["stamp_ns"]), poses["T_odometry"], poses["T_prior"], poses["T_world_cam"],
                   bool(d["tracked"]), bool(d["skipped"]), str(d["reason"]), int(d["matches"]), int(d["gaussians"]),
                   int(d["seeded"]), {str(k): float(v) for k, v in d["timings_s"].items()},
                   int(d["tracking_iterations"]), int(d["submap_id"]), bool(d["closed_submap"]),
                   int(d["mapping_iterations"]), float(d["revisit_share"]))

    @property
    def rejected(self) -> bool:
        """Tracking ran and its result was rejected (the prior stands)."""
        return not self.tracked and not self.skipped and self.reason not in ("first keyframe", "empty map", NO_TIME)

    @property
    def correction(self) -> np.ndarray:
        """(4, 4) world-frame correction of the odometry: ``T_world_cam @ inv(T_odometry)``."""
        return self.T_world_cam @ inverse(self.T_odometry)


@dataclass
class _Previous:
    record_features: Features  # without the dense descriptor map (only the current keyframe's is read)
    T_odometry: np.ndarray
    T_world_cam: np.ndarray
    view: MappingView
    reset_counter: int
    points_cam: np.ndarray  # (N, 3) its keypoints' stereo points, its camera frame


class _ActiveSubmap:
    """The keyframe entries, encoded images and trajectory length of the submap being mapped."""

    def __init__(self, submap_id: int) -> None:
        self.submap_id = submap_id
        self.entries: list[KeyframeEntry] = []
        self.images: dict[int, bytes] = {}
        self.length_m = 0.0

    def add(self, entry: KeyframeEntry, image: Optional[bytes]) -> None:
        if self.entries:
            self.length_m += float(np.linalg.norm(entry.T_world_cam[:3, 3] - self.entries[-1].T_world_cam[:3, 3]))
        self.entries.append(entry)
        if image is not None:
            self.images[entry.keyframe_id] = image


class GaussianSlam:
    """The Gaussian map of one flight (its active submap) and the poses of its mapping keyframes."""

    def __init__(self, cfg: Config, intrinsics: PinholeIntrinsics, matcher: Optional[LightGlueMatcher],
                 backend: str = "auto", on_submap: Optional[Callable[[Submap], object]] = None,
                 first_submap_id: int = 0) -> None:
        """matcher: LightGlue for the warp terms (None: no warp loss); on_submap: takes each closed submap (the
        store's ``write``; None: closed submaps are dropped); first_submap_id: the id of the first one."""
        self.cfg = cfg
        self.intrinsics = intrinsics
        self.matcher = matcher
        self.backend = backend
        self.on_submap = on_submap
        self.submap = _ActiveSubmap(first_submap_id)
        self.mapper = self._new_mapper()
        self.outcomes: list[KeyframeOutcome] = []
        self.gaussian_counts: list[tuple[int, int]] = []  # (keyframe index, Gaussians after it)
        self._previous: Optional[_Previous] = None

    def _new_mapper(self) -> GaussianMapper:
        """An empty map for the active submap (its window's random choice seeded by the submap id)."""
        return GaussianMapper(self.cfg.mapping, seed=self.cfg.gs.seed + self.submap.submap_id, backend=self.backend)

    def process(self, record: KeyframeRecord, budget: Optional[TimeBudget] = None, track_it: bool = True) -> \
            KeyframeOutcome:
        """Track and map one mapping keyframe; bad input (no valid depth, NaN) gives a skipped outcome and a log line.
        budget: the live mapping's time for the whole keyframe: tracking stops at ``gs.live_tracking_share`` of it,
        mapping at its end, each after its fewest iterations (mapping: none when another keyframe already waits as
        it starts: the keyframe is then only seeded; None: the configured iterations, always). track_it
        False: mapped at the prior, untracked (reason ``NO_TIME``: the live budget had no time for tracking)."""
        track_stop = None if budget is None else budget.stop_at(self.cfg.gs.live_tracking_share)
        map_stop = None if budget is None else budget.stop_at(1.0)
        # behind (another keyframe already waits): seeded only, optimised in the windows of the keyframes after it
        fewest = 0 if budget is not None and budget.waiting() else self.cfg.gs.live_min_mapping_iterations
        timings: dict[str, float] = {}
        prior = self._prior(record)
        problem = self._check(record)
        if problem:
            log.warning("gaussian map: keyframe %d skipped: %s", record.index, problem)
            return self._keep(KeyframeOutcome(record.index, record.stamp_ns, record.T_world_cam, prior, prior, False,
                                              True, problem, 0, len(self.mapper), 0, timings))
        view = MappingView.from_record(record, self.intrinsics, self.cfg.gs.render_scale, self.cfg.mapping.seed_max_depth_m)
        view.T_world_cam = prior
        self.mapper.drop_non_finite()
        result: Optional[TrackingResult] = None
        matches, revisit = 0, 0.0
        no_time = not track_it and len(self.mapper) > 0 and self._previous is not None
        if len(self.mapper) and self._previous is not None and not no_time:
            t = time.perf_counter()
            revisit = self._earlier_pass_share(view)
            warp = None if revisit > self.cfg.tracking.revisit_share else self._warp_terms(record, view)
            timings["match"] = time.perf_counter() - t
            matches = 0 if warp is None else len(warp)
            result = track(self.mapper.gaussians, view, prior, warp, self.cfg.tracking, self.backend, track_stop)
            timings["track"] = result.seconds
            view.T_world_cam = result.T_world_cam
        step: MappingStep = self.mapper.add_keyframe(view, map_stop, fewest)
        timings["seed"], timings["map"] = step.seed_s, step.optimise_s
        tracked = result is not None and result.accepted
        submap_id = self.submap.submap_id
        closed, boundary_step = self._add_to_submap(record, view, tracked, timings, map_stop, fewest)
        step = boundary_step or step
        self.gaussian_counts.append((record.index, step.gaussians))
        reason = "" if result is None else result.reason
        if result is None:
            reason = NO_TIME if no_time else "first keyframe" if len(self.outcomes) == 0 else "empty map"
        return self._keep(KeyframeOutcome(record.index, record.stamp_ns, record.T_world_cam, prior, view.T_world_cam,
                                          tracked, False, reason, matches, step.gaussians, step.seeded, timings,
                                          0 if result is None else result.iterations, submap_id, closed,
                                          step.iterations, revisit))

    def catalogue(self, record: KeyframeRecord) -> KeyframeOutcome:
        """A mapping keyframe the mapping had no time for: into the submap's keyframe database (for loop closure) at
        its prior pose, neither tracked nor mapped (a skipped outcome, reason ``not mapped``); only where it closes
        the submap does it seed the next one (without optimising: the mapping is behind)."""
        prior = self._prior(record)
        problem = self._check(record)
        if problem:
            return self._keep(KeyframeOutcome(record.index, record.stamp_ns, record.T_world_cam, prior, prior, False,
                                              True, problem, 0, len(self.mapper), 0, {}))
        view = MappingView.from_record(record, self.intrinsics, self.cfg.gs.render_scale, self.cfg.mapping.seed_max_depth_m)
        view.T_world_cam = prior
        submap_id = self.submap.submap_id
        timings: dict[str, float] = {}
        closed, _ = self._add_to_submap(record, view, False, timings, stop=lambda: True, fewest=0)
        return self._keep(KeyframeOutcome(record.index, record.stamp_ns, record.T_world_cam, prior, prior, False, True,
                                          "not mapped", 0, len(self.mapper), 0, timings, 0, submap_id, closed))

    def _add_to_submap(self, record: KeyframeRecord, view: MappingView, tracked: bool, timings: dict,
                       stop: Optional[Callable[[], bool]] = None,
                       fewest: int = 0) -> tuple[bool, Optional[MappingStep]]:
        """The keyframe into the active submap's database; when that closes the submap, the next starts from it
        (seeded afresh and mapped until ``stop``, after ``fewest`` iterations; None: the configured ones; its mapping
        step is returned). Returns (closed, that step)."""
        self.submap.add(self._entry(record, view.T_world_cam, tracked), self._image(record))
        step = None
        closed = self.submap.length_m > self.cfg.submap.length_m
        if closed:
            t = time.perf_counter()
            boundary = (self.submap.entries[-1], self.submap.images.get(record.index))
            self._close_submap()
            self.submap.add(*boundary)  # the boundary keyframe is the first of the next submap too
            step = self.mapper.add_keyframe(view, stop, fewest)
            timings["submap"] = time.perf_counter() - t
        f = record.features
        self._previous = _Previous(Features(f.keypoints, f.scores, f.descriptors, f.image_size), record.T_world_cam,
                                   view.T_world_cam, view, record.reset_counter, record.points_cam)
        return closed, step

    # -- submaps ------------------------------------------------------------------------------
    def _entry(self, record: KeyframeRecord, T_world_cam: np.ndarray, tracked: bool) -> KeyframeEntry:
        """The keyframe database's entry, with the odometry's edge from the previous mapping keyframe (none after a
        restarted pose chain)."""
        p = self._previous
        if p is None or p.reset_counter != record.reset_counter:
            return KeyframeEntry.from_record(record, T_world_cam, tracked, np.eye(4), 0.0)
        return KeyframeEntry.from_record(record, T_world_cam, tracked, inverse(p.T_odometry) @ record.T_world_cam,
                                         record.edge_quality)

    def _image(self, record: KeyframeRecord) -> Optional[bytes]:
        store = self.cfg.store
        return encode_image(record.image, store.image_format, store.jpeg_quality) if store.keyframe_images else None

    def _close_submap(self) -> Optional[Submap]:
        """Hand the active submap to ``on_submap`` and start an empty one."""
        active, closed = self.submap, None
        if active.entries and self.mapper.gaussians is not None:
            closed = Submap(active.submap_id, self.mapper.gaussians, KeyframeDatabase.from_entries(active.entries),
                            active.images, active.length_m)
            if self.on_submap is not None:
                self.on_submap(closed)
        self.submap = _ActiveSubmap(active.submap_id + (closed is not None))
        self.mapper = self._new_mapper()
        return closed

    def finish(self) -> Optional[Submap]:
        """End of the flight: the active submap is closed (and handed on) as it is."""
        return self._close_submap()

    def _keep(self, outcome: KeyframeOutcome) -> KeyframeOutcome:
        self.outcomes.append(outcome)
        return outcome

    def _check(self, record: KeyframeRecord) -> str:
        depth = record.depth
        valid = np.isfinite(depth) & (depth > 0) & (depth <= self.cfg.mapping.seed_max_depth_m)
        if not valid.any():
            return "no valid stereo depth"
        if record.image.shape[:2] != (self.intrinsics.height, self.intrinsics.width):
            return f"image {record.image.shape[1]}x{record.image.shape[0]} is not the rig's " \
                   f"{self.intrinsics.width}x{self.intrinsics.height}"
        return ""

    def _prior(self, record: KeyframeRecord) -> np.ndarray:
        """The previous tracked pose moved by the odometry's motion since (the odometry pose for the first)."""
        if self._previous is None:
            return np.asarray(record.T_world_cam, np.float64).copy()
        p = self._previous
        return p.T_world_cam @ inverse(p.T_odometry) @ record.T_world_cam

    def _earlier_pass_share(self, view: MappingView) -> float:
        """The share of ``view`` (at its prior) that the map holds from an earlier pass over the same ground (0 when
        the warp loss is off: the share changes nothing then)."""
        t = self.cfg.tracking
        if not t.warp_loss or t.revisit_share >= 1 or not self.submap.entries:
            return 0.0
        entries = self.submap.entries
        earlier = earlier_pass_keyframes(np.array([e.T_world_cam[:3, 3] for e in entries]), view.T_world_cam[:3, 3],
                                         t.revisit_keyframes, t.revisit_path_ratio)
        ids = torch.as_tensor([e.keyframe_id for e in entries])[torch.from_numpy(earlier)]
        gaussians = self.mapper.gaussians
        return earlier_pass_share(gaussians, torch.isin(gaussians.keyframe_ids, ids.to(gaussians.keyframe_ids.device)),
                                  view.camera, view.T_world_cam, self.backend)

    def _warp_terms(self, record: KeyframeRecord, view: MappingView) -> Optional[WarpTerms]:
        """LightGlue matches to the previous mapping keyframe, its keypoints lifted with their own stereo depth (or,
        ``tracking.warp_lift: rendered``, with the map's depth rendered at its pose)."""
        if self.matcher is None or not self.cfg.tracking.warp_loss:
            return None
        prev = self._previous
        if len(prev.record_features) == 0 or len(record.features) == 0:
            return None
        m = self.matcher.match(prev.record_features, record.features)
        if len(m.index0) == 0:
            return None
        f = prev.record_features
        args = (prev.T_world_cam, f.keypoints[m.index0], f.descriptors[m.index0], record.features.keypoints[m.index1],
                record.features.descriptor_map, view.camera, view.camera.width / self.intrinsics.width,
                self.cfg.tracking, self.mapper.gaussians.means.dtype)
        if self.cfg.tracking.warp_lift == "stereo":
            return warp_terms(None, *args, stereo_points_prev=prev.points_cam[m.index0])
        with torch.no_grad():
            out = self.mapper.render(prev.view)
        return warp_terms(out, *args, stereo_depth_prev=prev.view.depth.numpy())
