"""Where the Gaussian SLAM runs: in the caller's thread (:class:`InlineMapping`, offline runs: deterministic for a
seed) or in its own OS process at lower priority (:class:`LiveMapping`, the onboard process: tracking and mapping
never delay the frame path).

The live hand-over is a ``multiprocessing`` pipe carrying bytes only, never pickles: a mapping keyframe goes as its
:class:`KeyframeRecord` archive, an outcome comes back as JSON. Keyframes wait in a backlog of ``gs.live_backlog``;
when it is full the oldest waiting one is not mapped but only catalogued: its entry goes into the submap's keyframe
database (loop closure needs every keyframe; cataloguing costs milliseconds) and it is counted (``dropped_backlog``:
not mapped). Beyond ``CATALOGUE_BACKLOG`` more waiting, the oldest is dropped outright (``dropped_catalogue``).
Each keyframe to map goes with its time budget (``gs.live_time_budget``): a share of the mean interval between the
last mapping keyframes, divided among those waiting, and ended early once another keyframe waits (a count in shared
memory), so that tracking and mapping run as many iterations as the flight leaves time for (at most the configured
ones) instead of falling behind. Where the costs the mapping process reported say tracking does not fit beside the
fewest mapping iterations, the keyframe goes to be mapped untracked, without its dense descriptor map (only tracking
reads it, and it is most of a record's bytes); see ``onboard.slam.budget``. If the mapping process dies, the odometry
goes on uncorrected and the status says so.

With a flight folder (opened by ``onboard.submap.store.open_flight``), the closed submaps are written into it where
the mapping runs, and :meth:`close` writes the last one and marks the flight complete.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import multiprocessing
import os
import struct
import threading
import time
from pathlib import Path
from typing import Optional

import numpy as np

from ..config import Config
from ..frontend.features import REPO_MODELS, LightGlueMatcher
from ..frontend.keyframe_record import KeyframeRecord
from ..geometry.camera import PinholeIntrinsics, StereoCalibration
from ..submap.store import SubmapStore
from .budget import KeyframeCosts, TimeBudget
from .gaussian_slam import NO_TIME, GaussianSlam, KeyframeOutcome

log = logging.getLogger(__name__)

_KEYFRAME, _CATALOGUE, _FINISH, _QUIT = b"K", b"C", b"F", b"Q"
CATALOGUE_BACKLOG = 32  # keyframes waiting to be catalogued at most (each takes milliseconds in the mapping process)
BUDGET_WINDOW = 8  # submission intervals the time budget is the mean of
_KEYFRAME_HEADER = "<d?"  # a keyframe to map: its time budget in s (NaN: none), whether to track it
_KEYFRAME_HEADER_SIZE = struct.calcsize(_KEYFRAME_HEADER)
_READY, _OUTCOME, _FINISHED, _ERROR = b"R", b"O", b"D", b"E"


class _Counts:
    def __init__(self) -> None:
        self.submitted = 0
        self.processed = 0
        self.dropped_backlog = 0  # not mapped (catalogued only, when the live mapping is behind)
        self.catalogued = 0
        self.dropped_catalogue = 0
        self.tracked = 0
        self.rejected = 0
        self.skipped = 0
        self.untracked = 0  # mapped, but its time budget held no tracking
        self.seeded_only = 0  # mapped without an iteration of its own (another keyframe already waited)
        self.gaussians = 0
        self.last_ms = 0.0
        self.mapping_iterations = 0  # over all mapped keyframes
        self.tracking_iterations = 0

    def add(self, outcome: KeyframeOutcome, seconds: float) -> None:
        self.processed += 1
        self.tracked += outcome.tracked
        self.skipped += outcome.skipped
        self.rejected += outcome.rejected
        self.untracked += outcome.reason == NO_TIME
        self.seeded_only += not outcome.skipped and outcome.mapping_iterations == 0
        self.gaussians = outcome.gaussians
        self.last_ms = seconds * 1e3
        self.mapping_iterations += outcome.mapping_iterations
        self.tracking_iterations += outcome.tracking_iterations

    def as_dict(self) -> dict:
        return dict(vars(self))


def slam_with_store(cfg: Config, intrinsics: PinholeIntrinsics, matcher: Optional[LightGlueMatcher],
                    flight_dir: Optional[str | Path]) -> tuple[GaussianSlam, Optional[SubmapStore]]:
    """The Gaussian SLAM writing its closed submaps into ``flight_dir`` (None: kept nowhere)."""
    store = None if flight_dir is None else SubmapStore(flight_dir, cfg.store)
    slam = GaussianSlam(cfg, intrinsics, matcher, on_submap=None if store is None else store.write,
                        first_submap_id=0 if store is None else store.next_submap_id)
    return slam, store


def _finish(slam: GaussianSlam, store: Optional[SubmapStore]) -> dict:
    """End of flight: the last submap written, the flight marked complete; the store's status."""
    slam.finish()
    if store is None:
        return {}
    store.finish()
    return store.status()


class InlineMapping:
    """Each mapping keyframe tracked and mapped in the caller's thread, at once."""

    def __init__(self, cfg: Config, calibration: StereoCalibration, matcher: Optional[LightGlueMatcher],
                 flight_dir: Optional[str | Path] = None) -> None:
        self.slam, self.store = slam_with_store(cfg, calibration.intrinsics, matcher, flight_dir)
        self.counts = _Counts()
        self._outcomes: list[KeyframeOutcome] = []

    def submit(self, record: KeyframeRecord) -> None:
        self.counts.submitted += 1
        t = time.perf_counter()
        outcome = self.slam.process(record)
        self.counts.add(outcome, time.perf_counter() - t)
        self._outcomes.append(outcome)

    def take_outcomes(self) -> list[KeyframeOutcome]:
        out, self._outcomes = self._outcomes, []
        return out

    def status(self) -> dict:
        return {"mode": "inline", **self.counts.as_dict(), "submap": self.slam.submap.submap_id,
                **({} if self.store is None else {"store": self.store.status()})}

    def degraded(self) -> list[str]:
        return []

    def close(self) -> dict:
        """Write the last submap and mark the flight complete; the store's status ({} without a flight folder)."""
        return _finish(self.slam, self.store)


def _warm_up(slam: GaussianSlam) -> None:
    """Run what the first keyframe runs once, before it comes: the renderer's kernels (forward and backward, map and
    pose: numba compiles them or loads them from its cache), an Adam step (its first one imports seconds of torch)
    and a LightGlue match (onnxruntime's first run allocates its arena)."""
    import torch

    from ..frontend.features import Features
    from ..mapping.losses import ssim
    from ..splat.gaussians import GaussianMap
    from ..splat.render import render

    cam = slam.intrinsics.scaled(0.1)
    g = GaussianMap.create(np.array([[0.0, 0.0, 3.0]]), np.array([0.2]), np.array([[0.5, 0.5, 0.5]]), np.array([0.5]),
                           isotropic=True)
    optimizer = g.optimizer({name: 1e-3 for name in g.parameters()})
    delta = torch.zeros(6, requires_grad=True)
    out = render(g, cam, np.eye(4), pose_delta=delta)
    (out.color.sum() + out.depth.sum() + out.silhouette.sum() + ssim(out.color, out.color.detach())).backward()
    optimizer.step()
    if slam.matcher is not None:
        rng = np.random.default_rng(0)
        size = (slam.intrinsics.width, slam.intrinsics.height)
        n, dim = slam.cfg.features.max_keypoints, 128  # ALIKED-n16's descriptor size
        keypoints = (rng.random((n, 2)) * size).astype(np.float32)
        descriptors = rng.standard_normal((n, dim)).astype(np.float32)
        descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
        features = Features(keypoints, np.full(n, 0.5, np.float32), descriptors, size)
        slam.matcher.match(features, features)


def live_config(cfg: Config) -> Config:
    """The config the mapping process runs with: ``gs.live_mapping_iterations`` / ``gs.live_tracking_iterations`` in
    place of ``mapping.iterations`` / ``tracking.iterations`` where set."""
    g = cfg.gs
    mapping = cfg.mapping if g.live_mapping_iterations is None else \
        cfg.mapping.model_copy(update={"iterations": g.live_mapping_iterations})
    tracking = cfg.tracking if g.live_tracking_iterations is None else \
        cfg.tracking.model_copy(update={"iterations": g.live_tracking_iterations})
    return cfg.model_copy(update={"mapping": mapping, "tracking": tracking})


def _worker(conn, config_json: str, flight_dir: Optional[str], waiting_to_map) -> None:
    """The mapping process: records in, outcomes out, until told to quit or the pipe closes. waiting_to_map: the shared
    count of keyframes waiting to be mapped (a nonzero count ends the current keyframe's time budget)."""
    try:
        os.nice(Config.model_validate_json(config_json).gs.live_nice)
    except OSError:
        pass
    import numba
    import torch

    cfg = live_config(Config.model_validate_json(config_json))
    threads = cfg.gs.live_threads
    numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    torch.set_num_threads(threads)
    models = REPO_MODELS if cfg.features.models_dir is None else cfg.resolve_path(cfg.features.models_dir)
    features = cfg.features.model_copy(update={"threads": threads})  # one thread: no onnxruntime pool spinning
    matcher = LightGlueMatcher(features, models) if cfg.tracking.warp_loss else None
    slam, store = slam_with_store(cfg, cfg.rig.calibration.intrinsics, matcher, flight_dir)
    _warm_up(slam)
    conn.send_bytes(_READY)
    while True:
        try:
            message = conn.recv_bytes()
        except EOFError:
            return
        kind, body = message[:1], message[1:]
        try:
            if kind == _KEYFRAME:
                budget, track_it = struct.unpack(_KEYFRAME_HEADER, body[:_KEYFRAME_HEADER_SIZE])
                budget = None if np.isnan(budget) else TimeBudget(budget, lambda: waiting_to_map.value > 0)
                outcome = slam.process(KeyframeRecord.from_bytes(body[_KEYFRAME_HEADER_SIZE:]), budget, bool(track_it))
            elif kind == _CATALOGUE:
                outcome = slam.catalogue(KeyframeRecord.from_bytes(body))
            if kind in (_KEYFRAME, _CATALOGUE):
                reply = {"outcome": outcome.to_json(), "submap": slam.submap.submap_id,
                         "store": None if store is None else store.status()}
                conn.send_bytes(_OUTCOME + json.dumps(reply).encode())
            elif kind == _FINISH:
                conn.send_bytes(_FINISHED + json.dumps(_finish(slam, store)).encode())
            elif kind == _QUIT:
                return
        except Exception as e:  # one bad keyframe must not end the map: say so, go on
            log.exception("mapping process: %s", e)
            conn.send_bytes(_ERROR + f"{type(e).__name__}: {e}".encode())


class LiveMapping:
    """The Gaussian SLAM in a mapping process; :meth:`submit` never blocks."""

    def __init__(self, cfg: Config, flight_dir: Optional[str | Path] = None) -> None:
        """flight_dir: where the mapping process writes the closed submaps (opened by ``open_flight``)."""
        self.cfg = cfg
        self.counts = _Counts()
        self.store_status: Optional[dict] = None
        self.submap_id = 0
        context = multiprocessing.get_context("spawn")
        self._conn, child = context.Pipe()
        folder = None if flight_dir is None else str(Path(flight_dir).resolve())
        self._waiting_to_map = context.Value("i", 0, lock=False)  # shared memory: read by the mapping process
        self._process = context.Process(target=_worker, args=(child, cfg.model_dump_json(), folder,
                                                              self._waiting_to_map),
                                         name="lsg-mapping", daemon=True)
        self._process.start()
        child.close()
        try:
            ready = self._conn.poll(cfg.gs.live_start_timeout_s) and self._conn.recv_bytes() == _READY
        except (EOFError, OSError):
            ready = False
        if not ready:
            self._process.kill()
            self._process.join(5)
            raise RuntimeError(f"the mapping process did not start within {cfg.gs.live_start_timeout_s:g} s (exit code "
                               f"{self._process.exitcode}; its error is above); gs.enabled=false runs without the map")
        self._pending: collections.deque[list] = collections.deque()  # [record, map it]
        self._submitted_at: collections.deque[float] = collections.deque(maxlen=BUDGET_WINDOW + 1)
        self._costs = KeyframeCosts(cfg.gs.live_min_mapping_iterations)  # what tracking and mapping cost there
        self._outcomes: list[KeyframeOutcome] = []
        self._lock = threading.Condition()
        self._closing = False
        self.failed: Optional[str] = None
        self._errors = 0
        self._link = threading.Thread(target=self._run_link, name="mapping-link", daemon=True)
        self._link.start()

    def submit(self, record: KeyframeRecord) -> None:
        """Hand a mapping keyframe over; when ``gs.live_backlog`` wait to be mapped already, the oldest of them will
        only be catalogued (see the module docstring)."""
        with self._lock:
            self.counts.submitted += 1
            self._submitted_at.append(time.monotonic())
            to_map = [item for item in self._pending if item[1]]
            if len(to_map) >= self.cfg.gs.live_backlog:
                to_map[0][1] = False
                self.counts.dropped_backlog += 1
            if len(self._pending) - len(to_map) >= CATALOGUE_BACKLOG:
                del self._pending[next(i for i, item in enumerate(self._pending) if not item[1])]
                self.counts.dropped_catalogue += 1
            self._pending.append([record, True])
            self._count_waiting()
            self._lock.notify()

    def take_outcomes(self) -> list[KeyframeOutcome]:
        with self._lock:
            out, self._outcomes = self._outcomes, []
        return out

    def _run_link(self) -> None:
        """Send the oldest waiting keyframe, wait for its outcome, repeat."""
        while True:
            with self._lock:
                while not self._pending and not self._closing:
                    self._lock.wait(0.5)
                if not self._pending:
                    return
                record, map_it = self._pending.popleft()
                self._count_waiting()
                budget = self._budget_s() if map_it else None
                track_it = map_it and (budget is None or
                                       self._costs.tracking_fits(budget, self._waiting_to_map.value > 0))
            if map_it:
                header = _KEYFRAME + struct.pack(_KEYFRAME_HEADER, float("nan") if budget is None else budget, track_it)
            else:
                header = _CATALOGUE
            if not track_it:  # only tracking reads the dense descriptor map: 90 % of a record (21 MB at 640x480)
                record = dataclasses.replace(record, features=dataclasses.replace(record.features, descriptor_map=None))
            t = time.perf_counter()
            try:
                self._conn.send_bytes(header + record.to_bytes())
                reply = self._conn.recv_bytes()
            except (EOFError, OSError, BrokenPipeError) as e:
                self._fail(f"the mapping process is gone ({type(e).__name__})")
                return
            if reply[:1] == _OUTCOME:
                message = json.loads(reply[1:])
                outcome = KeyframeOutcome.from_json(message["outcome"])
                with self._lock:
                    if map_it:
                        self.counts.add(outcome, time.perf_counter() - t)
                        self._outcomes.append(outcome)
                        self._costs.observe(outcome.timings_s, outcome.tracking_iterations,
                                            outcome.mapping_iterations)
                    else:  # its pose is the prior: nothing to correct the odometry with
                        self.counts.catalogued += 1
                    self.store_status, self.submap_id = message["store"], message["submap"]
            else:
                self._errors += 1
                log.warning("mapping process: keyframe %d failed: %s", record.index, reply[1:].decode(errors="replace"))

    def _count_waiting(self) -> None:
        """Tell the mapping process how many keyframes wait to be mapped (under the lock)."""
        self._waiting_to_map.value = sum(1 for item in self._pending if item[1])

    def _budget_s(self) -> Optional[float]:
        """The next keyframe's time budget (under the lock, once it is taken from the backlog): ``gs.live_budget_share``
        of the mean interval between the last ``BUDGET_WINDOW`` submissions, shared with the keyframes still waiting
        to be mapped (before two: ``gs.live_first_interval_s``; None: ``gs.live_time_budget`` off)."""
        g, times = self.cfg.gs, self._submitted_at
        if not g.live_time_budget:
            return None
        interval = (times[-1] - times[0]) / (len(times) - 1) if len(times) > 1 else g.live_first_interval_s
        return g.live_budget_share * interval / (1 + self._waiting_to_map.value)

    def _fail(self, why: str) -> None:
        if self.failed is None:
            log.error("gaussian map: %s; the odometry goes on uncorrected", why)
        self.failed = why
        with self._lock:
            self._pending.clear()
            self._count_waiting()

    def status(self) -> dict:
        with self._lock:
            waiting = len(self._pending)
            counts = self.counts.as_dict()
        return {"mode": "live", **counts, "waiting": waiting, "errors": self._errors, "submap": self.submap_id,
                "health": "ok" if self.failed is None else f"failed: {self.failed}",
                **({} if self.store_status is None else {"store": self.store_status})}

    def degraded(self) -> list[str]:
        if self.failed is not None:
            return [f"gaussian map off: {self.failed}"]
        return []

    def close(self, timeout: float = 120.0) -> dict:
        """Finish the keyframes waiting (within ``timeout``), write the last submap and mark the flight complete, stop
        the process; the store's status ({} without a flight folder or when the process is gone)."""
        with self._lock:
            self._closing = True
            self._lock.notify_all()
        self._link.join(timeout)
        status: dict = {}
        if self.failed is None and not self._link.is_alive():
            try:
                self._conn.send_bytes(_FINISH)
                reply = self._conn.recv_bytes() if self._conn.poll(timeout) else b""
                status = json.loads(reply[1:]) if reply[:1] == _FINISHED else {}
                self._conn.send_bytes(_QUIT)
            except (EOFError, OSError):
                pass
        self._process.join(10)
        if self._process.is_alive():
            self._process.kill()
        return status
