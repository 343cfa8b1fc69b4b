"""The onboard estimator: the keyframe odometry at frame rate, its poses corrected by the Gaussian map.

Every odometry keyframe with dense depth is offered to :class:`MappingKeyframeSelector`; the mapping keyframes go to
the Gaussian SLAM (``onboard.slam``: in the caller's thread offline, in a mapping process live). Each outcome gives a
world-frame correction ``C = T_tracked @ inv(T_odometry)`` of its keyframe; every frame's pose goes out as
``C @ T_odometry`` with the latest correction, so that frames after a tracked keyframe are chained from its corrected
pose. A correction that moves the current pose by more than ``gs.max_correction_m`` is a re-initialisation: the
frame's ``reset_counter`` is the odometry's plus the count of those. ``gs.correct_odometry: false``: the map is built
and tracked on, the poses go out as the odometry's. ``gs.enabled: false``: the odometry alone.

With a flight folder, the closed submaps are written into it (``onboard.submap``); a folder that holds a flight
already is resumed: a new segment with a new odometry origin, ``reset_counter`` starting above the last one sent.
"""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path
from typing import Optional

import numpy as np

from .config import Config
from .frontend.keyframe_record import KeyframeRecord
from .frontend.odometry import OdometryResult, StereoOdometry
from .geometry.camera import StereoCalibration
from .io.frames import StereoFrame
from .slam.gaussian_slam import KeyframeOutcome
from .slam.live import InlineMapping, LiveMapping
from .slam.selection import MappingKeyframeSelector
from .submap.store import FlightStart, note_reset_counter, open_flight

log = logging.getLogger(__name__)


class PoseCorrection:
    """The world-frame correction of the odometry's poses from the latest keyframe outcome, and the count of
    corrections large enough to be re-initialisations."""

    def __init__(self, max_correction_m: float) -> None:
        self.max_correction_m = max_correction_m
        self.T = np.eye(4)
        self.reinitialisations = 0

    def apply(self, outcome: KeyframeOutcome, T_odometry_now: np.ndarray) -> None:
        """Take ``outcome``'s correction; ``T_odometry_now``: the current odometry pose (where the jump is measured)."""
        new = outcome.correction
        moved = np.linalg.norm((new @ T_odometry_now)[:3, 3] - (self.T @ T_odometry_now)[:3, 3])
        self.reinitialisations += int(moved > self.max_correction_m)
        self.T = new

    def __call__(self, T_odometry: np.ndarray) -> np.ndarray:
        """(4, 4) the corrected pose of an odometry pose."""
        return self.T @ T_odometry


class SlamEstimator:
    """``process(frame) -> OdometryResult`` with the Gaussian map's corrections (one instance per flight)."""

    def __init__(self, cfg: Config, calibration: Optional[StereoCalibration] = None,
                 initial_pose: np.ndarray = np.eye(4), live: Optional[bool] = None,
                 flight_dir: Optional[str | Path] = None, **parts) -> None:
        """live: the mapping process (default ``gs.live``); flight_dir: the flight folder the submaps are written to
        (created, or resumed when it holds a flight; None: the map is kept nowhere); parts: the odometry's shared
        models (stereo, extractor, matcher)."""
        calibration = calibration or cfg.rig.calibration
        self.cfg = cfg
        self.flight_dir = Path(flight_dir) if flight_dir is not None and cfg.gs.enabled else None
        self.flight: Optional[FlightStart] = None if self.flight_dir is None else open_flight(self.flight_dir, cfg)
        self.reset_offset = 0 if self.flight is None else self.flight.reset_offset
        self.mapping = None
        self.selector = MappingKeyframeSelector(cfg.gs.keyframe_translation_m, cfg.gs.keyframe_rotation_deg)
        if cfg.gs.enabled and (cfg.gs.live if live is None else live):
            self.mapping = LiveMapping(cfg, self.flight_dir)
        sink = self._on_keyframe if cfg.gs.enabled else None
        self.odometry = StereoOdometry(cfg, calibration=calibration, initial_pose=initial_pose, keyframe_sink=sink,
                                       **parts)
        if cfg.gs.enabled and self.mapping is None:
            self.mapping = InlineMapping(cfg, calibration, self.odometry.matcher if cfg.tracking.warp_loss else None,
                                         self.flight_dir)
        self.outcomes: list[KeyframeOutcome] = []
        self.correction = PoseCorrection(cfg.gs.max_correction_m)
        self._edge_quality = 1.0  # the odometry's lowest pose quality since the last mapping keyframe
        self._noted_reset = -1
        self._note_reset()

    def _on_keyframe(self, record: KeyframeRecord) -> None:
        if self.selector.select(record.T_world_cam, record.reset_counter):
            self.mapping.submit(replace(record, edge_quality=self._edge_quality))
            self._edge_quality = 1.0

    def process(self, frame: StereoFrame) -> OdometryResult:
        r = self.odometry.process(frame)
        if self.mapping is None:
            return r
        self._edge_quality = min(self._edge_quality, max(0.0, r.quality) if r.posed else 0.0)  # untracked: a guess
        for outcome in self.mapping.take_outcomes():
            if self.cfg.gs.correct_odometry:
                self.correction.apply(outcome, r.T_world_cam)
            self.outcomes.append(outcome)
        out = replace(r, T_world_cam=self.correction(r.T_world_cam), reset_counter=self.reset_counter)
        self._note_reset()
        return out

    def _note_reset(self) -> None:
        """Keep the last ``reset_counter`` in the flight folder (when it changes: rarely), for a resumed flight."""
        if self.flight_dir is not None and self.reset_counter != self._noted_reset:
            self._noted_reset = self.reset_counter
            try:
                note_reset_counter(self.flight_dir, self._noted_reset)
            except OSError as e:
                log.warning("flight folder: cannot note reset_counter: %s", e)

    @property
    def stats(self):
        return self.odometry.stats

    @property
    def reset_counter(self) -> int:
        return self.odometry.reset_counter + self.correction.reinitialisations + self.reset_offset

    def degraded(self) -> list[str]:
        return self.odometry.degraded() + ([] if self.mapping is None else self.mapping.degraded())

    def mapping_status(self) -> Optional[dict]:
        """The Gaussian map's counters (None when it is off)."""
        if self.mapping is None:
            return None
        return {**self.mapping.status(), "reinitialisations": self.correction.reinitialisations}

    def close(self) -> dict:
        """Stop the odometry's worker and the mapping (the last submap written and the flight marked complete in the
        flight folder); returns the store's status ({} without one)."""
        self.odometry.close()
        if self.mapping is None:
            return {}
        return self.mapping.close()
