"""The live hand-over: mapping keyframes to a mapping process and outcomes back (two real OS processes over a
pipe carrying bytes), the backlog bound dropping and counting, the time budget catching up with a burst, the last submap written to the flight folder at the
end."""
import time

import numpy as np
import pytest

from onboard.slam.live import LiveMapping
from onboard.submap.format import read_flight, validate_flight
from onboard.submap.store import open_flight

from .gs_scene import pose, rendered_record, textured_scene
from .test_gaussian_slam import _cfg


@pytest.fixture(scope="module")
def scene():
    return textured_scene()


def _wait_for(mapping, n, timeout=120.0):
    got, t0 = [], time.monotonic()
    while len(got) < n and time.monotonic() - t0 < timeout:
        got += mapping.take_outcomes()
        time.sleep(0.05)
    return got


def test_keyframes_reach_the_mapping_process_and_corrections_come_back(scene, tmp_path):
    cfg = _cfg("gs.live_backlog=3", "gs.live_time_budget=false")  # every keyframe tracked, however fast they come
    open_flight(tmp_path / "flight", cfg)
    mapping = LiveMapping(cfg, tmp_path / "flight")
    try:
        truth = [pose(0.02 * i) for i in range(3)]
        records = [rendered_record(scene, T, i) for i, T in enumerate(truth)]
        t = time.perf_counter()
        for r in records:
            mapping.submit(r)
        assert time.perf_counter() - t < 0.5  # handing over never waits for the mapping
        outcomes = _wait_for(mapping, 3)
        assert [o.index for o in outcomes] == [0, 1, 2]
        assert outcomes[0].reason == "first keyframe" and all(o.tracked for o in outcomes[1:])
        for o, T in zip(outcomes, truth):  # the poses handed over come back with their corrections
            np.testing.assert_allclose(o.T_odometry, T, atol=1e-12)
            np.testing.assert_allclose(o.correction @ o.T_odometry, o.T_world_cam, atol=1e-9)
        status = mapping.status()
        assert status["processed"] == 3 and status["dropped_backlog"] == 0 and status["health"] == "ok"
    finally:
        store = mapping.close()
    assert store["written"] == 1 and read_flight(tmp_path / "flight")["complete"]
    (submap,) = validate_flight(tmp_path / "flight")  # written by the mapping process
    assert len(submap.gaussians) == outcomes[-1].gaussians and submap.keyframes.ids.tolist() == [0, 1, 2]
    np.testing.assert_allclose(submap.keyframes.T_world_cam, [o.T_world_cam for o in outcomes], atol=1e-12)


def test_a_full_backlog_maps_the_newest_and_catalogues_the_others(scene, tmp_path):
    """Keyframes the mapping has no time for are not mapped but still enter the keyframe database (loop closure)."""
    cfg = _cfg("gs.live_backlog=1", "mapping.iterations=30")
    open_flight(tmp_path / "flight", cfg)
    mapping = LiveMapping(cfg, tmp_path / "flight")
    try:
        records = [rendered_record(scene, pose(0.01 * i), i) for i in range(6)]
        for r in records:  # far faster than the process maps: one in work, one waiting to be mapped
            mapping.submit(r)
        status = mapping.status()
        assert status["submitted"] == 6 and status["dropped_backlog"] >= 3
        outcomes = _wait_for(mapping, 6 - status["dropped_backlog"])
        assert len(outcomes) == 6 - status["dropped_backlog"]
        assert outcomes[-1].index == 5  # the newest is always mapped
    finally:
        mapping.close()
    final = mapping.status()
    assert final["catalogued"] == final["dropped_backlog"] and final["dropped_catalogue"] == 0
    (submap,) = validate_flight(tmp_path / "flight")
    assert submap.keyframes.ids.tolist() == [0, 1, 2, 3, 4, 5]  # every keyframe is in the database
    mapped = {o.index for o in outcomes}
    assert set(np.unique(submap.gaussians.keyframe_ids.numpy()).tolist()) <= mapped


def test_under_the_time_budget_a_burst_is_mapped_whole_at_the_fewest_iterations(scene):
    """A keyframe waiting ends the one in work at its fewest iterations, and one that starts with others waiting is
    seeded only: the mapping catches up instead of dropping."""
    cfg = _cfg("gs.live_backlog=4", "gs.live_mapping_iterations=40", "gs.live_tracking_iterations=40")
    records = [rendered_record(scene, pose(0.01 * i), i) for i in range(4)]  # rendered first: submitted at once
    mapping = LiveMapping(cfg)
    try:
        for r in records:
            mapping.submit(r)
        outcomes = _wait_for(mapping, 4)
        status = mapping.status()
    finally:
        mapping.close()
    assert [o.index for o in outcomes] == [0, 1, 2, 3] and status["dropped_backlog"] == 0
    fewest = cfg.gs.live_min_mapping_iterations
    iterations = [(o.index, o.mapping_iterations, o.tracking_iterations, o.reason) for o in outcomes]
    assert outcomes[0].mapping_iterations <= fewest, iterations  # the next came while it was mapped
    assert all(o.mapping_iterations == 0 for o in outcomes[1:3]), iterations  # others waited as each started: seeded
    assert outcomes[3].mapping_iterations >= fewest and status["seeded_only"] >= 2, iterations
    assert status["mapping_iterations"] < 4 * 40 / 2


def test_a_dead_mapping_process_is_reported_and_submitting_goes_on(scene):
    mapping = LiveMapping(_cfg())
    try:
        mapping._process.kill()
        mapping._process.join(10)
        record = rendered_record(scene, pose(), 0)
        for _ in range(3):
            mapping.submit(record)  # never raises, never blocks
        t0 = time.monotonic()
        while mapping.failed is None and time.monotonic() - t0 < 10:
            time.sleep(0.05)
        assert mapping.status()["health"].startswith("failed: the mapping process is gone")
        assert mapping.degraded() and "gaussian map off" in mapping.degraded()[0]
        mapping.submit(record)
    finally:
        mapping.close()
