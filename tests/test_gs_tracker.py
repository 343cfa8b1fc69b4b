"""Gaussian-splatting tracking: a pose 5 cm / 2 degrees off converges on a known map with the render loss alone,
the warp loss alone and both; a stop ends it after its fewest steps; a rejected result keeps the start pose; keypoints whose rendered depth disagrees with
the stereo depth are left out of the warp loss; keypoints lifted with their own stereo points (no render)."""
import numpy as np
import pytest
import torch

from onboard.config import TrackingConfig
from onboard.frontend.features import DescriptorMap
from onboard.geometry.se3 import inverse, rotation_angle_deg, transform_points
from onboard.splat.render import render
from onboard.tracking.gs_tracker import MIN_STEPS, WarpTerms, track, warp_terms

from .gs_scene import CAMERA, pose, rendered_view, textured_scene

TRUE = pose(0.1, -0.05, 0.2, 1.0, -2.0, 0.5)
START = TRUE @ pose(0.03, -0.03, 0.028, 1.2, 1.0, -1.2)  # 5 cm and 2 degrees off
# more steps than the paper's 50: from 5 cm at Adam's 2 mm steps the pose needs ~25 just to get there
CONVERGE = dict(iterations=200, patience=30, max_jump_m=0.2, max_jump_deg=5.0)


@pytest.fixture(scope="module")
def scene():
    return textured_scene()


def _descriptor_map(seed: int = 0) -> DescriptorMap:
    """A smooth random 'dense descriptor map' over the camera's image (four components, as ALIKED's)."""
    rng = np.random.default_rng(seed)
    w, h = CAMERA.width, CAMERA.height
    comps = []
    for div in (1, 2, 8, 32):
        c = rng.normal(size=(1, 32, max(2, h // div), max(2, w // div))).astype(np.float32)
        if div == 1:  # smooth the full-resolution component so that it has gradients to follow
            import cv2
            c = np.stack([cv2.GaussianBlur(c[0, i], (0, 0), 4) for i in range(32)])[None]
        comps.append(np.ascontiguousarray(c))
    return DescriptorMap(tuple(comps), (0, 0), (w, h), 1.0)


def _warp_terms(view, rng) -> WarpTerms:
    """100 surface points seen at the true pose: where they project (the 'matches') and the descriptors there."""
    d = view.depth.numpy()
    v, u = np.nonzero(d > 0)
    pick = rng.choice(len(u), 100, replace=False)
    uv = np.stack([u[pick], v[pick]], axis=1).astype(np.float64)
    points = transform_points(TRUE, CAMERA.unproject(uv, d[v[pick], u[pick]]))
    dmap = _descriptor_map()
    desc = dmap.sample(uv.astype(np.float32))
    return WarpTerms(torch.as_tensor(points, dtype=torch.float32), torch.as_tensor(uv, dtype=torch.float32),
                     torch.as_tensor(desc), dmap, 1.0)


def _errors(T):
    step = inverse(TRUE) @ T
    return np.linalg.norm(step[:3, 3]), rotation_angle_deg(step[:3, :3])


@pytest.mark.parametrize("render_loss,warp_loss", [(True, False), (False, True), (True, True)])
def test_tracking_converges_from_5cm_2deg(scene, render_loss, warp_loss):
    view = rendered_view(scene, TRUE)
    t0, r0 = _errors(START)
    assert 0.045 < t0 < 0.055 and 1.9 < r0 < 2.1
    cfg = TrackingConfig(render_loss=render_loss, warp_loss=warp_loss, **CONVERGE)
    warp = _warp_terms(view, np.random.default_rng(1)) if warp_loss else None
    result = track(scene, view, START, warp, cfg)
    t, r = _errors(result.T_world_cam)
    assert result.accepted and result.loss_best < result.loss_start
    assert t < 0.005 and r < 0.1, (t, r)
    R = result.T_world_cam[:3, :3]  # a rotation to float64 precision (it is optimised in float32)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


def test_a_jump_is_rejected_and_the_start_pose_stands(scene):
    view = rendered_view(scene, TRUE)
    cfg = TrackingConfig(warp_loss=False, iterations=200, patience=30, max_jump_m=0.01)  # 1 cm: the 5 cm fix is a jump
    result = track(scene, view, START, None, cfg)
    assert not result.accepted and result.reason == "jump"
    np.testing.assert_array_equal(result.T_world_cam, START)


def test_a_stop_ends_tracking_after_its_fewest_steps_keeping_the_best_pose(scene):
    view = rendered_view(scene, TRUE)
    result = track(scene, view, START, None, TrackingConfig(warp_loss=False, **CONVERGE), stop=lambda: True)
    assert result.iterations == MIN_STEPS and result.accepted
    assert _errors(result.T_world_cam)[0] < _errors(START)[0]  # its best pose, a step nearer


def test_an_empty_view_of_the_map_is_rejected(scene):
    view = rendered_view(scene, TRUE)
    away = START @ pose(ry=180.0)  # facing away from the wall: nothing under the silhouette mask
    result = track(scene, view, away, None, TrackingConfig(warp_loss=False))
    assert not result.accepted and result.reason == "map does not cover the view"
    np.testing.assert_array_equal(result.T_world_cam, away)


def test_keypoints_whose_rendered_depth_disagrees_with_stereo_are_masked(scene):
    view = rendered_view(scene, TRUE)
    with torch.no_grad():
        out = render(scene, CAMERA, TRUE)
    covered = (out.silhouette.numpy() > 0.99) & (view.depth.numpy() > 0)
    v, u = np.nonzero(covered)
    pick = np.random.default_rng(2).choice(len(u), 40, replace=False)
    keypoints = np.stack([u[pick], v[pick]], axis=1).astype(np.float64)  # pixel_scale 1: full = render resolution
    stereo = (out.depth / out.silhouette.clamp_min(1e-6)).numpy().copy()
    stereo[v[pick[:10]], u[pick[:10]]] *= 1.3  # ten keypoints on a depth the map renders 30 % off
    desc = np.zeros((40, 8), np.float32)
    args = (out, TRUE, keypoints, desc, keypoints, None, CAMERA, 1.0)
    kept = warp_terms(*args, TrackingConfig(warp_depth_agreement=0.1), stereo_depth_prev=stereo)
    assert len(kept) == 30
    np.testing.assert_allclose(kept.uv_match.numpy(), keypoints[10:], atol=1e-4)
    assert len(warp_terms(*args, TrackingConfig(warp_depth_agreement=0.0), stereo_depth_prev=stereo)) == 40
    assert len(warp_terms(*args, TrackingConfig())) == 40  # without stereo depth: nothing to compare with


def test_keypoints_lifted_with_their_own_stereo_points_need_no_render(scene):
    rng = np.random.default_rng(3)
    keypoints = rng.uniform(0, [CAMERA.width - 1, CAMERA.height - 1], (20, 2))
    points_cam = CAMERA.unproject(keypoints, rng.uniform(1.0, 5.0, 20))
    points_cam[:5] = CAMERA.unproject(keypoints[:5], np.full(5, 40.0))  # beyond max_keypoint_depth_m (30 m)
    desc = np.zeros((20, 8), np.float32)
    terms = warp_terms(None, TRUE, keypoints, desc, keypoints, None, CAMERA, 1.0, TrackingConfig(),
                       stereo_points_prev=points_cam)
    assert len(terms) == 15
    np.testing.assert_allclose(terms.points_world.numpy(), transform_points(TRUE, points_cam[5:]), atol=1e-5)
    np.testing.assert_allclose(terms.uv_match.numpy(), keypoints[5:], atol=1e-4)
