"""The live mapping's time budget: a stop at its share of the seconds or as soon as a keyframe waits; the running
costs that decide whether tracking fits beside the mapping, re-measured at least once in ``REFRESH`` keyframes."""
import time

from onboard.slam.budget import REFRESH, KeyframeCosts, TimeBudget
from onboard.tracking.gs_tracker import MIN_STEPS


def test_a_stop_comes_at_its_share_of_the_budget():
    stop = TimeBudget(0.2).stop_at(0.5)
    assert not stop()
    time.sleep(0.12)
    assert stop()
    assert not TimeBudget(10.0).stop_at(1.0)()


def test_a_waiting_keyframe_stops_at_once():
    waiting = [False]
    stop = TimeBudget(60.0, lambda: waiting[0]).stop_at(1.0)
    assert not stop()
    waiting[0] = True
    assert stop()


def _measured(match=0.3, step=0.1, seed=0.05, iteration=0.2) -> KeyframeCosts:
    costs = KeyframeCosts(min_mapping_iterations=2)
    costs.observe({"match": match, "track": step * 4, "seed": seed, "map": iteration * 5}, 4, 5)
    return costs


def test_tracking_fits_only_where_the_measured_costs_allow():
    assert KeyframeCosts(2).tracking_fits(0.001)  # nothing measured yet: track (and so measure)
    costs = _measured()
    needed = 0.3 + MIN_STEPS * 0.1 + 0.05 + 2 * 0.2
    assert costs.tracking_fits(needed + 0.01)
    assert not costs.tracking_fits(needed - 0.01)


def test_tracking_is_re_measured_once_in_refresh_keyframes():
    costs = _measured()
    fits = [costs.tracking_fits(0.1) for _ in range(2 * REFRESH)]
    assert fits == ([False] * (REFRESH - 1) + [True]) * 2


def test_no_re_measuring_while_a_keyframe_waits():
    costs = _measured()
    assert not any(costs.tracking_fits(0.1) for _ in range(REFRESH - 1))
    assert not costs.tracking_fits(0.1, waiting=True) and costs.tracking_fits(0.1)


def test_costs_are_running_means():
    costs = _measured(match=1.0)
    costs.observe({"match": 0.0}, 0, 0)  # a keyframe with a match but no tracking steps or mapping
    assert 0.0 < costs.match_s < 1.0 and costs.tracking_step_s == 0.1 and costs.mapping_iteration_s == 0.2
