"""The live mapping's time budget per keyframe (:class:`TimeBudget`), what a keyframe's tracking and mapping cost on
this computer now, and whether its tracking fits the budget beside its mapping (:class:`KeyframeCosts`, kept by the
live hand-over from the timings the mapping process reports, so that an untracked keyframe is sent without what
only tracking reads).

A budget ends at its seconds or as soon as another mapping keyframe is waiting, whichever comes first: then tracking
and mapping stop at their fewest steps, and the mapping process never falls behind by more than those.

The map comes first: it is what the flight leaves behind (and what offboard refinement starts from), while a
tracked pose corrects the odometry by millimetres on these flights. So when a keyframe's budget does not hold both
tracking (the LightGlue match and its fewest steps) and the fewest mapping iterations, tracking is left out and the
odometry's prior stands. Costs are running means of what the last keyframes measured (CPU share changes with the
load); tracking runs at least once in ``REFRESH`` keyframes (at the first after them with none waiting) so that its
cost stays measured.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Optional

from ..tracking.gs_tracker import MIN_STEPS

ALPHA = 0.3  # weight of the newest measurement in the running means
REFRESH = 8  # at least one keyframe in this many is tracked (when none waits)


@dataclass(frozen=True)
class TimeBudget:
    """One keyframe's time: ``seconds`` of wall time from its start; ``waiting``: whether another keyframe waits to
    be mapped (then every stop says stop)."""

    seconds: float
    waiting: Callable[[], bool] = lambda: False

    def stop_at(self, share: float) -> Callable[[], bool]:
        """A stop (for ``track`` / ``GaussianMapper.add_keyframe``) at ``share`` of the budget from now, or as soon as
        a keyframe waits."""
        end = time.perf_counter() + share * self.seconds
        return lambda: time.perf_counter() >= end or self.waiting()


def _mean(old: Optional[float], new: float) -> float:
    return new if old is None else (1 - ALPHA) * old + ALPHA * new


class KeyframeCosts:
    """Running means of the seconds a keyframe's stages took: matching (LightGlue and the previous keyframe's
    render), a tracking step, seeding and a mapping iteration."""

    def __init__(self, min_mapping_iterations: int) -> None:
        self.min_mapping_iterations = min_mapping_iterations
        self.match_s: Optional[float] = None
        self.tracking_step_s: Optional[float] = None
        self.seed_s: Optional[float] = None
        self.mapping_iteration_s: Optional[float] = None
        self._untracked = 0  # keyframes in a row left untracked for want of time

    def observe(self, timings: dict[str, float], tracking_iterations: int, mapping_iterations: int) -> None:
        """One keyframe's ``timings`` (seconds by stage: ``match``, ``track``, ``seed``, ``map``) and iterations."""
        if "match" in timings:
            self.match_s = _mean(self.match_s, timings["match"])
        if tracking_iterations and "track" in timings:
            self.tracking_step_s = _mean(self.tracking_step_s, timings["track"] / tracking_iterations)
        if "seed" in timings:
            self.seed_s = _mean(self.seed_s, timings["seed"])
        if mapping_iterations and "map" in timings:
            self.mapping_iteration_s = _mean(self.mapping_iteration_s, timings["map"] / mapping_iterations)

    def tracking_fits(self, budget_s: float, waiting: bool = False) -> bool:
        """Whether tracking and the fewest mapping iterations fit ``budget_s`` (unmeasured costs: yes; and yes once
        ``REFRESH`` - 1 keyframes in a row were left untracked, unless a keyframe is ``waiting``). Counts the
        keyframes left untracked."""
        costs = (self.match_s, self.tracking_step_s, self.seed_s, self.mapping_iteration_s)
        if any(c is None for c in costs) or (self._untracked >= REFRESH - 1 and not waiting):
            self._untracked = 0
            return True
        needed = self.match_s + MIN_STEPS * self.tracking_step_s + self.seed_s + \
            self.min_mapping_iterations * self.mapping_iteration_s
        if needed <= budget_s:
            self._untracked = 0
            return True
        self._untracked += 1
        return False
