"""Gaussian adjustment: every Gaussian moves rigidly with the correction of the keyframe that created it."""
import numpy as np
import pytest
import torch

from offboard.adjustment import adjust_submap, move_gaussians
from onboard.geometry.se3 import inverse, make_pose, so3_exp, transform_points
from onboard.splat import GaussianMap, render

from .gs_scene import CAMERA, pose, textured_scene
from .submap_fixtures import make_submap


def test_each_gaussian_keeps_its_place_in_its_keyframes_camera():
    rng = np.random.default_rng(0)
    n = 300
    g = GaussianMap.create(rng.normal(size=(n, 3)), rng.uniform(0.01, 0.1, (n, 3)), rng.uniform(0, 1, (n, 3)),
                           rng.uniform(0.1, 0.9, n), quats=rng.normal(size=(n, 4)), keyframe_ids=rng.integers(0, 3, n))
    old = {k: make_pose(so3_exp(rng.normal(size=3) * 0.3), rng.normal(size=3)) for k in range(3)}
    new = {k: make_pose(so3_exp(rng.normal(size=3) * 0.3), rng.normal(size=3)) for k in range(3)}
    moved = move_gaussians(g, {k: new[k] @ inverse(old[k]) for k in (0, 1)})  # keyframe 2 has no correction
    ids = g.keyframe_ids.numpy()
    for k in (0, 1):
        rows = ids == k
        np.testing.assert_allclose(transform_points(inverse(new[k]), moved.means.detach().numpy()[rows]),
                                   transform_points(inverse(old[k]), g.means.detach().numpy()[rows]), atol=1e-5)
        # orientation in the keyframe's camera: R_cam = R_cam_world @ R_gaussian, the same before and after
        def in_camera(gm, T):
            from onboard.geometry.se3 import quat_to_rot
            return np.array([T[:3, :3].T @ quat_to_rot(q) for q in gm.rotations.detach().numpy()[rows]])
        np.testing.assert_allclose(in_camera(moved, new[k]), in_camera(g, old[k]), atol=1e-5)
    np.testing.assert_array_equal(moved.means.detach().numpy()[ids == 2], g.means.detach().numpy()[ids == 2])
    for name in ("log_scales", "colors", "logit_opacities"):
        torch.testing.assert_close(getattr(moved, name), getattr(g, name).detach())


def test_a_keyframes_view_of_its_own_gaussians_is_unchanged():
    scene = textured_scene(spacing=0.08)
    T_old = pose(ry=15.0, rx=8.0)  # an oblique view: no two Gaussians at one depth (their blending order is kept)
    T_new = make_pose(so3_exp([0.1, -0.3, 0.05]), [2.0, -1.0, 0.5]) @ T_old
    moved = move_gaussians(scene, {0: T_new @ inverse(T_old)})
    with torch.no_grad():
        a, b = render(scene, CAMERA, T_old), render(moved, CAMERA, T_new)
    torch.testing.assert_close(b.color, a.color, atol=2e-3, rtol=0)  # float32 round-off at a few edge pixels
    torch.testing.assert_close(b.depth, a.depth, atol=1e-3, rtol=0)


def test_adjusting_a_submap_moves_its_database_poses_too():
    m = make_submap(0, keyframes=3)
    ids = m.keyframes.ids.tolist()
    target = {ids[0]: m.keyframes.T_world_cam[0], ids[1]: make_pose(np.eye(3), [5.0, 0, 0])}
    adjusted = adjust_submap(m, target)
    np.testing.assert_allclose(adjusted.keyframes.T_world_cam[1], target[ids[1]])
    np.testing.assert_allclose(adjusted.keyframes.T_world_cam[2], m.keyframes.T_world_cam[2])  # no new pose: stays
    np.testing.assert_array_equal(adjusted.keyframes.T_odometry, m.keyframes.T_odometry)
    rows = m.gaussians.keyframe_ids.numpy() == ids[1]
    shift = target[ids[1]][:3, 3] - m.keyframes.T_world_cam[1][:3, 3]
    np.testing.assert_allclose(adjusted.gaussians.means.detach().numpy()[rows],
                               m.gaussians.means.detach().numpy()[rows] + shift, atol=1e-5)
    assert len(adjusted.gaussians) == len(m.gaussians)
