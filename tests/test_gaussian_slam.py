"""The Gaussian SLAM per mapping keyframe: the prior chained from the last tracked pose, tracking correcting a drifted
odometry pose on a known scene, bad keyframes skipped with a log line, a rejected result keeping the prior, a keyframe
without time to track mapped untracked."""
import logging
from dataclasses import replace

import numpy as np
import pytest

from onboard.config import load_config
from onboard.geometry.se3 import inverse
from onboard.slam.budget import TimeBudget
from onboard.slam.gaussian_slam import NO_TIME, GaussianSlam, KeyframeOutcome

from .conftest import REPO
from .gs_scene import CAMERA, pose, rendered_record, textured_scene


def _cfg(*extra):
    rig = [f"rig.width={CAMERA.width}", f"rig.height={CAMERA.height}", f"rig.fx={CAMERA.fx}", f"rig.fy={CAMERA.fy}",
           f"rig.cx={CAMERA.cx}", f"rig.cy={CAMERA.cy}"]
    return load_config(REPO / "configs" / "sim_indoor.yaml",
                       rig + ["gs.render_scale=1.0", "mapping.iterations=40", "tracking.warp_loss=false",
                              "tracking.iterations=150", "tracking.patience=30", *extra])


@pytest.fixture(scope="module")
def scene():
    return textured_scene()


def test_tracking_reduces_a_drifted_odometry_error_and_the_next_prior_follows(scene):
    slam = GaussianSlam(_cfg("mapping.iterations=200"), CAMERA, None)  # a map fitted well (tools/bench/README.md)
    truth = [pose(0.0), pose(0.05, 0, 0.05, 0, 1, 0), pose(0.1, 0, 0.1, 0, 2, 0)]
    drift = pose(0.02, -0.015, 0.01, 0.3, -0.3, 0.2)  # what the odometry got wrong from the second keyframe on
    first = slam.process(rendered_record(scene, truth[0], 0))
    assert first.reason == "first keyframe" and not first.tracked and first.gaussians > 1000
    odometry = truth[1] @ drift
    second = slam.process(_with_pose(rendered_record(scene, truth[1], 1), odometry))
    assert second.tracked
    before = np.linalg.norm((inverse(truth[1]) @ odometry)[:3, 3])
    after = np.linalg.norm((inverse(truth[1]) @ second.T_world_cam)[:3, 3])
    # a map fitted to one view pulls the color minimum off the truth (tools/bench/README.md, Gaussian map): the
    # correction is partial here; on the known map (test_gs_tracker) tracking converges to under 5 mm
    assert after < before, (before, after)
    # the third keyframe's prior: the second's tracked pose moved by the odometry's motion between them
    third = slam.process(_with_pose(rendered_record(scene, truth[2], 2), truth[2] @ drift))
    expected = second.T_world_cam @ inverse(odometry) @ (truth[2] @ drift)
    np.testing.assert_allclose(third.T_prior, expected, atol=1e-9)
    np.testing.assert_allclose(second.correction @ odometry, second.T_world_cam, atol=1e-9)


def _with_pose(record, T):
    return replace(record, T_world_cam=T)


@pytest.mark.parametrize("depth_value,why", [(0.0, "no valid stereo depth"), (np.nan, "no valid stereo depth")])
def test_a_keyframe_without_usable_depth_is_skipped_with_a_log_line(scene, caplog, depth_value, why):
    slam = GaussianSlam(_cfg(), CAMERA, None)
    record = rendered_record(scene, pose(), 0)
    bad = _with_pose(record, record.T_world_cam)
    bad.depth[:] = depth_value
    with caplog.at_level(logging.WARNING):
        outcome = slam.process(bad)
    assert outcome.skipped and outcome.reason == why and not outcome.tracked and outcome.gaussians == 0
    assert f"keyframe 0 skipped: {why}" in caplog.text
    np.testing.assert_array_equal(outcome.T_world_cam, record.T_world_cam)
    # the map starts with the next good keyframe
    good = slam.process(rendered_record(scene, pose(0.02), 1))
    assert not good.skipped and good.gaussians > 1000


def test_partly_nan_depth_is_mapped_where_valid(scene):
    slam = GaussianSlam(_cfg(), CAMERA, None)
    record = rendered_record(scene, pose(), 0)
    record.depth[:, : CAMERA.width // 2] = np.nan
    outcome = slam.process(record)
    assert not outcome.skipped and outcome.gaussians > 500
    assert np.isfinite(slam.mapper.gaussians.means.detach().numpy()).all()


def test_a_rejected_tracking_result_leaves_the_prior(scene):
    slam = GaussianSlam(_cfg("tracking.max_jump_m=0.002"), CAMERA, None)
    slam.process(rendered_record(scene, pose(), 0))
    odometry = pose(0.05) @ pose(0.03, 0, 0, 0, 1, 0)  # 3 cm off: fixing it is a 'jump' beyond 2 mm
    outcome = slam.process(_with_pose(rendered_record(scene, pose(0.05), 1), odometry))
    assert not outcome.tracked and outcome.reason == "jump"
    np.testing.assert_array_equal(outcome.T_world_cam, outcome.T_prior)
    np.testing.assert_allclose(outcome.T_prior, odometry, atol=1e-12)


def test_a_keyframe_without_time_to_track_is_mapped_untracked_at_the_fewest_iterations(scene):
    slam = GaussianSlam(_cfg(), CAMERA, None)
    for i in range(2):
        slam.process(rendered_record(scene, pose(0.02 * i), i), TimeBudget(60.0))
    record = rendered_record(scene, pose(0.04), 2)
    outcome = slam.process(replace(record, features=replace(record.features, descriptor_map=None)), TimeBudget(1e-6),
                           track_it=False)
    assert outcome.reason == NO_TIME and not outcome.tracked and not outcome.rejected and not outcome.skipped
    assert outcome.mapping_iterations == slam.cfg.gs.live_min_mapping_iterations
    np.testing.assert_array_equal(outcome.T_world_cam, outcome.T_prior)
    assert slam.mapper.views[-1].keyframe_id == 2  # mapped: its view joined the map's windows


def test_an_outcome_survives_its_json():
    o = KeyframeOutcome(3, 99, np.eye(4), pose(0.1), pose(0.2), True, False, "", 12, 100, 5, {"track": 0.5}, 7)
    back = KeyframeOutcome.from_json(o.to_json())
    np.testing.assert_array_equal(back.T_world_cam, o.T_world_cam)
    assert (back.index, back.tracked, back.matches, back.timings_s) == (3, True, 12, {"track": 0.5})


def test_submaps_close_at_their_length_and_share_the_boundary_keyframe(scene):
    closed = []
    slam = GaussianSlam(_cfg("submap.length_m=0.06", "mapping.iterations=5", "tracking.iterations=5"), CAMERA, None,
                        on_submap=closed.append, first_submap_id=7)
    outcomes = [slam.process(rendered_record(scene, pose(0.04 * i), i)) for i in range(4)]
    # after keyframe 2 the submap holds ~0.08 m > 0.06 m: closed with 0, 1, 2; the next one starts at 2
    assert [o.closed_submap for o in outcomes] == [False, False, True, False]
    assert [o.submap_id for o in outcomes] == [7, 7, 7, 8]
    assert len(closed) == 1 and closed[0].submap_id == 7 and closed[0].keyframes.ids.tolist() == [0, 1, 2]
    assert len(slam.mapper.views) == 2  # only the active submap (keyframes 2, 3) is kept in memory
    last = slam.finish()
    assert last.submap_id == 8 and last.keyframes.ids.tolist() == [2, 3]
    np.testing.assert_array_equal(last.keyframes.T_world_cam[0], closed[0].keyframes.T_world_cam[-1])
    np.testing.assert_allclose(last.length_m, 0.04, atol=0.01)
    # every Gaussian keeps the keyframe that created it: the boundary keyframe seeds the new submap afresh
    assert set(last.gaussians.keyframe_ids.tolist()) <= {2, 3} and 2 in set(last.gaussians.keyframe_ids.tolist())
    assert set(closed[0].gaussians.keyframe_ids.tolist()) <= {0, 1, 2}
    assert sorted(last.images) == [2, 3] and last.images[2] == closed[0].images[2]
    # the odometry's edge from the previous mapping keyframe, with its quality
    edge = last.keyframes.edge_T[1]
    np.testing.assert_allclose(edge[:3, 3], [0.04, 0, 0], atol=1e-9)
    assert closed[0].keyframes.edge_quality.tolist() == [0.0, 1.0, 1.0]


@pytest.mark.parametrize("catalogued", [False, True])
def test_the_next_submap_starts_within_the_live_budget(scene, catalogued):
    """The boundary keyframe seeds the next submap at the fewest mapping iterations once its budget is spent (none
    when it is only catalogued: the mapping is behind), not at the configured ones."""
    slam = GaussianSlam(_cfg("submap.length_m=0.06", "mapping.iterations=30"), CAMERA, None)
    for i in range(2):
        assert slam.process(rendered_record(scene, pose(0.04 * i), i), TimeBudget(60.0),
                            track_it=False).mapping_iterations == 30
    record = rendered_record(scene, pose(0.08), 2)
    outcome = slam.catalogue(record) if catalogued else slam.process(record, TimeBudget(1e-6), track_it=False)
    assert outcome.closed_submap and slam.submap.submap_id == 1
    assert [v.keyframe_id for v in slam.mapper.views] == [2]  # the next submap is seeded from the boundary keyframe
    assert outcome.mapping_iterations == (0 if catalogued else slam.cfg.gs.live_min_mapping_iterations)


def test_a_keyframe_starting_behind_another_is_seeded_only(scene):
    """Another keyframe already waits: this one is seeded and joins the windows, without an iteration of its own."""
    slam = GaussianSlam(_cfg(), CAMERA, None)
    slam.process(rendered_record(scene, pose(0.0), 0), TimeBudget(60.0))
    outcome = slam.process(rendered_record(scene, pose(0.05), 1), TimeBudget(60.0, lambda: True), track_it=False)
    assert outcome.mapping_iterations == 0 and not outcome.skipped and outcome.reason == NO_TIME
    assert [v.keyframe_id for v in slam.mapper.views] == [0, 1]
