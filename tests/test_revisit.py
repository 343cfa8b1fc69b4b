"""The earlier pass: keyframes flown past are not one, a loop's start is; the share of a view it makes up; a revisited
keyframe tracked by the render loss alone (no LightGlue matching), a new one by both losses."""
from dataclasses import replace

import numpy as np
import pytest
import torch

from onboard.config import FeatureConfig
from onboard.frontend.features import AlikedExtractor, LightGlueMatcher
from onboard.slam.gaussian_slam import GaussianSlam
from onboard.splat import render
from onboard.tracking.revisit import earlier_pass_keyframes, earlier_pass_share

from .gs_scene import CAMERA, pose, rendered_record, textured_scene
from .test_gaussian_slam import _cfg


def test_keyframes_flown_past_in_a_straight_line_are_not_an_earlier_pass():
    line = np.stack([np.zeros(30), np.zeros(30), np.arange(30) * 0.5], axis=1)
    assert not earlier_pass_keyframes(line, np.array([0, 0, 15.0]), 10, 2.0).any()


def test_the_start_of_a_loop_is_an_earlier_pass_once_the_drone_is_back():
    angle = np.linspace(0, 2 * np.pi, 41)[:-1]
    circle = np.stack([np.cos(angle), np.sin(angle), np.zeros_like(angle)], axis=1) * 2.0
    flags = earlier_pass_keyframes(circle, np.array([2.0, 0, 0]), 10, 2.0)
    assert flags[:5].all()  # the start, beside the current camera after 12.6 m around
    assert not flags[-10:].any()  # the last ten keyframes: never, however close
    # the far side of the circle: the path since (about half the loop, 6.3 m) is under twice the distance (4 m)
    assert not flags[20]


def test_the_share_is_the_flagged_gaussians_part_of_the_silhouette():
    scene = textured_scene()
    box = torch.as_tensor(np.isclose(scene.means[:, 2].detach().numpy(), 2.2))
    T = pose()
    assert earlier_pass_share(scene, torch.zeros(len(scene), dtype=torch.bool), CAMERA, T) == 0.0
    assert earlier_pass_share(scene, torch.ones(len(scene), dtype=torch.bool), CAMERA, T) == pytest.approx(1.0, abs=1e-5)
    # the box is in front of the wall: its part of the silhouette is its own silhouette, rendered alone
    with torch.no_grad():
        expected = float(render(scene.select(box), CAMERA, T).silhouette.sum() / render(scene, CAMERA, T).silhouette.sum())
    assert 0.1 < expected < 0.3
    assert earlier_pass_share(scene, box, CAMERA, T) == pytest.approx(expected, rel=1e-3)


def _with_features(record, extractor):
    """The record with ALIKED keypoints (and its dense descriptor map) lifted with its depth, as the odometry's."""
    f = extractor.extract(record.image, with_descriptor_map=True, scale=1.0)
    u, v = np.rint(f.keypoints).astype(int).T
    depth = record.depth[v, u]
    keep = depth > 0
    f = replace(f, keypoints=f.keypoints[keep], scores=f.scores[keep], descriptors=f.descriptors[keep])
    points = CAMERA.unproject(f.keypoints.astype(np.float64), depth[keep].astype(np.float64))
    return replace(record, features=f, points_cam=points)


@pytest.mark.parametrize("revisit_share,render_alone", [(0.5, True), (1.0, False)])
def test_a_revisited_keyframe_is_tracked_by_the_render_loss_alone(revisit_share, render_alone):
    scene = textured_scene()
    extractor, matcher = AlikedExtractor(FeatureConfig()), LightGlueMatcher(FeatureConfig())
    cfg = _cfg("tracking.warp_loss=true", "tracking.revisit_keyframes=2", "tracking.revisit_path_ratio=2",
               f"tracking.revisit_share={revisit_share}", "mapping.iterations=5", "tracking.iterations=10")
    slam = GaussianSlam(cfg, CAMERA, matcher)
    # out 0.3 m and 0.6 m along x, then back to the start: its Gaussians are an earlier pass from there
    path = [pose(0.0), pose(0.3), pose(0.6), pose(0.02)]
    outcomes = [slam.process(_with_features(rendered_record(scene, T, i), extractor)) for i, T in enumerate(path)]
    assert all(o.revisit_share == 0.0 for o in outcomes[:3])
    assert outcomes[1].matches > 20 and outcomes[2].matches > 20  # new ground: tracked with the warp loss
    back = outcomes[3]
    assert back.tracked
    if render_alone:
        assert back.revisit_share > 0.5 and back.matches == 0
    else:
        assert back.revisit_share == 0.0 and back.matches > 20
