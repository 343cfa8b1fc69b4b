"""The onboard estimator with its flight folder: submaps written as the flight goes, the edge quality handed on, and
a restarted process resuming the flight with a new segment and a reset_counter above the last one sent."""
import numpy as np
import pytest

from onboard.pipeline import SlamEstimator
from onboard.submap.format import read_flight, validate_flight
from tools.sim.simulator import StereoSimulator

from .conftest import small_sim_config

SETTINGS = ("gs.live=false", "mapping.iterations=5", "tracking.iterations=5", "gs.keyframe_translation_m=0.05",
            "submap.length_m=0.15", "odometry.async_keyframes=false", "odometry.max_translation_m=0.05",
            "sim.trajectory.start_s=10.0")


@pytest.fixture(scope="module")
def frames():
    return list(StereoSimulator(small_sim_config("sim_indoor", 40, SETTINGS)))


def _fly(cfg, frames, flight_dir):
    estimator = SlamEstimator(cfg, calibration=frames[0].calibration, initial_pose=frames[0].T_world_cam,
                              flight_dir=flight_dir)
    results = [estimator.process(f) for f in frames]
    store = estimator.close()
    return estimator, results, store


def test_the_flight_folder_fills_as_the_flight_goes_and_a_restart_resumes_it(frames, tmp_path):
    cfg = small_sim_config("sim_indoor", 40, SETTINGS)
    first, results, store = _fly(cfg, frames[:25], tmp_path)
    assert not first.flight.resumed and store["written"] >= 2
    submaps = validate_flight(tmp_path)
    for a, b in zip(submaps, submaps[1:]):  # neighbours share their boundary keyframe
        assert a.keyframes.ids[-1] == b.keyframes.ids[0]
        np.testing.assert_array_equal(a.keyframes.T_world_cam[-1], b.keyframes.T_world_cam[0])
    kf = submaps[0].keyframes
    assert kf.edge_quality[0] == 0 and (kf.edge_quality[1:] > 0).all()  # the odometry's quality since the previous
    assert read_flight(tmp_path)["complete"]
    last_sent = results[-1].reset_counter
    # the process restarts (after a crash or a power cycle) on the same folder: a new segment, a new origin
    second, again, _ = _fly(cfg, frames[25:], tmp_path)
    assert second.flight.resumed and second.flight.first_submap == len(submaps)
    assert again[0].reset_counter == last_sent + 1  # the autopilot sees a reset
    flight = read_flight(tmp_path)
    assert [s["origin"] for s in flight["segments"]] == ["start", "resume"] and flight["complete"]
    ids = [m.submap_id for m in validate_flight(tmp_path)]
    assert ids == list(range(len(ids))) and len(ids) > len(submaps)


def test_without_correct_odometry_the_map_is_tracked_on_and_the_poses_sent_stay_the_odometrys(frames):
    def poses(*extra):
        cfg = small_sim_config("sim_indoor", 40, (*SETTINGS, *extra))
        estimator = SlamEstimator(cfg, calibration=frames[0].calibration, initial_pose=frames[0].T_world_cam)
        out = np.stack([estimator.process(f).T_world_cam for f in frames[:20]])
        estimator.close()
        return out, estimator.outcomes

    odometry, _ = poses("gs.enabled=false")
    corrected, outcomes = poses()
    uncorrected, tracked_on = poses("gs.correct_odometry=false")
    assert sum(o.tracked for o in outcomes) >= 1 and sum(o.tracked for o in tracked_on) >= 1
    assert np.abs(corrected - odometry).max() > 1e-6, "the tracked keyframes corrected the poses sent"
    np.testing.assert_allclose(uncorrected, odometry, atol=1e-9)
