"""``lsg offboard run``: loop closure and global optimisation of an uploaded flight folder, on what the drone
recorded and nothing else (no ground truth enters any stage: :mod:`offboard.loop_evaluation` compares afterwards).

Stages (each timed): validate the flight folder; VLAD descriptors of the keyframes (place recognition); candidate
search; verification (LightGlue + PnP, drift gate; one loop per query, the most inliers); pairwise consistency of
the loops; registration of the kept loops into their match's submap (render + warp loss); the GTSAM pose graph; the
Gaussian adjustment of every submap.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from onboard.config import Config, RigConfig, config_from_dict, with_overrides
from onboard.frontend.features import AlikedExtractor, LightGlueMatcher
from onboard.submap.format import FlightFormatError, Submap, read_flight, validate_flight

from .adjustment import adjust_submap
from .flight_keyframes import FlightKeyframes
from .loops.consistency import consistent_set
from .loops.place_recognition import fit_codebook, loop_candidates, vlad
from .loops.verification import Loop, LoopVerifier
from .pose_graph.graph import Edge, GraphResult, odometry_edges, optimize

Progress = Callable[[str], None]


@dataclass
class OffboardResult:
    """keyframes: the flight's nodes (onboard poses); loops: every verified candidate (accepted or not, one per
    query at most accepted); graph: the pose graph's solution; submaps: the adjusted submaps; seconds: per stage;
    skipped: (folder, error) of the submaps that failed validation and were left out."""

    flight: dict
    cfg: Config
    keyframes: FlightKeyframes
    loops: list[Loop]
    graph: GraphResult
    submaps: list[Submap]
    seconds: dict = field(default_factory=dict)
    skipped: list = field(default_factory=list)

    @property
    def accepted(self) -> list[Loop]:
        return [lp for lp in self.loops if lp.accepted]

    @property
    def poses_before(self) -> np.ndarray:
        return self.keyframes.poses

    @property
    def poses_after(self) -> np.ndarray:
        return self.graph.poses


def flight_config(flight: dict, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """The config the flight was flown with (``flight.json``), with ``key.sub=value`` overrides."""
    data = dict(flight.get("config") or {"rig": flight["rig"]})
    return config_from_dict(with_overrides(data, overrides), "flight.json config")


def _segment_starts(flight: dict) -> tuple[int, ...]:
    starts = [s.get("first_submap") for s in flight.get("segments", []) if isinstance(s, dict)]
    return tuple(int(s) for s in starts if isinstance(s, int)) or (0,)


def _stage(seconds: dict, name: str, t0: float) -> float:
    seconds[name] = seconds.get(name, 0.0) + time.perf_counter() - t0
    return time.perf_counter()


def close_loops(flight_dir: str | Path, overrides: list[str] | tuple[str, ...] = (),
                progress: Progress = lambda _m: None, matcher: Optional[LightGlueMatcher] = None,
                extractor: Optional[AlikedExtractor] = None,
                injected: tuple[tuple[int, int, np.ndarray], ...] = ()) -> OffboardResult:
    """Every stage on the flight in ``flight_dir``. A submap that fails validation is left out and reported
    (``skipped``); FlightFormatError naming the file when ``flight.json`` does not validate, or no submap does.

    injected: (query node, match node, T_match_query) loops added as if verification had passed them (the
    benchmark's false loop: what the consistency check and the pose graph make of a wrong edge)."""
    seconds: dict = {}
    t = time.perf_counter()
    flight = read_flight(flight_dir)
    cfg = flight_config(flight, overrides)
    skipped: list[tuple[str, str]] = []
    submaps = validate_flight(flight_dir, with_images=True, skipped=skipped)
    for folder, error in skipped:
        progress(f"skipped {folder}: {error}")
    if not submaps:
        raise FlightFormatError(flight_dir, "the flight holds no valid submap on disk")
    intrinsics = RigConfig(**flight["rig"]).calibration.intrinsics
    keyframes = FlightKeyframes(submaps, intrinsics, _segment_starts(flight))
    progress(f"flight {flight['flight_id']}: {len(submaps)} submaps, {len(keyframes)} keyframes, "
             f"{keyframes.path_length_m()[-1]:.0f} m flown")
    t = _stage(seconds, "validate", t)

    lc = cfg.loop
    all_desc = np.concatenate([keyframes.descriptors(i) for i in range(len(keyframes))])
    codebook = fit_codebook(all_desc, min(lc.codebook_size, max(2, len(all_desc) // 10)), cfg.gs.seed,
                            lc.codebook_samples)
    global_desc = np.stack([vlad(keyframes.descriptors(i), codebook) for i in range(len(keyframes))])
    t = _stage(seconds, "descriptors", t)
    candidates = loop_candidates(global_desc, keyframes.stamps_ns, [set(n.submaps) for n in keyframes.nodes],
                                 lc.top_k, lc.exclude_recent_s)
    t = _stage(seconds, "search", t)
    progress(f"place recognition: {len(candidates)} candidates ({lc.top_k} per keyframe at most)")

    matcher = matcher or LightGlueMatcher(cfg.features)
    extractor = extractor if extractor is not None else AlikedExtractor(cfg.features)
    verifier = LoopVerifier(keyframes, cfg, matcher, extractor)
    by_query: dict[int, list[Loop]] = {}
    for n, c in enumerate(candidates):
        by_query.setdefault(c.query, []).append(verifier.verify(c))
        if (n + 1) % max(1, len(candidates) // 10) == 0 or n + 1 == len(candidates):
            progress(f"verification: {n + 1}/{len(candidates)} candidates, "
                     f"{sum(lp.accepted for q in by_query.values() for lp in q)} pass")
    t = _stage(seconds, "verification", t)
    loops = []
    for tried in by_query.values():  # one loop per query: the candidate with the most inliers
        best = max((lp for lp in tried if lp.accepted), key=lambda lp: lp.inliers, default=None)
        for lp in tried:
            if lp.accepted and lp is not best:
                lp.accepted, lp.reason = False, "another candidate of this query has more inliers"
        loops += tried
    for q, m, T in injected:
        loops.append(verifier.injected(q, m, T))
    passing = [lp for lp in loops if lp.accepted]
    kept = set(consistent_set(passing, keyframes.poses, keyframes.path_length_m(), lc))
    for n, lp in enumerate(passing):
        if n not in kept:
            lp.accepted, lp.reason = False, "inconsistent with the other loops"
    accepted = [lp for lp in loops if lp.accepted]
    t = _stage(seconds, "consistency", t)
    for n, lp in enumerate(accepted):
        verifier.constrain(lp)
        if (n + 1) % max(1, len(accepted) // 5) == 0:
            progress(f"registration: {n + 1}/{len(accepted)} loops")
    t = _stage(seconds, "registration", t)
    progress(f"loops: {len(accepted)} accepted of {len(loops)} verified, {sum(lp.refined for lp in accepted)} "
             f"refined by registration")

    starts = frozenset(i for i, n in enumerate(keyframes.nodes) if i == 0 or n.segment != keyframes.nodes[i - 1].segment)
    measured = keyframes.odometry_edges_T if cfg.pose_graph.odometry_edges == "odometry" else None
    edges = odometry_edges(keyframes.poses, np.array([n.edge_quality for n in keyframes.nodes]), cfg.pose_graph,
                           breaks=starts, measured=measured)
    edges += [Edge(lp.match, lp.query, lp.T_match_query, lp.sigmas, loop=True) for lp in accepted]
    graph = optimize(keyframes.poses, edges, cfg.pose_graph, segment_starts=starts)
    t = _stage(seconds, "graph", t)
    progress(f"pose graph: {len(keyframes)} poses, {len(edges) - len(accepted)} odometry and {len(accepted)} loop "
             f"edges; error {graph.error_before:.4g} -> {graph.error_after:.4g} in {graph.iterations} iterations")

    per_submap: dict[int, dict[int, np.ndarray]] = {}
    for node, T in zip(keyframes.nodes, graph.poses):
        for s in node.submaps:
            per_submap.setdefault(s, {})[node.keyframe_id] = T
    adjusted = [adjust_submap(m, per_submap.get(m.submap_id, {})) for m in submaps]
    _stage(seconds, "adjustment", t)
    return OffboardResult(flight, cfg, keyframes, loops, graph, adjusted, seconds, skipped)
