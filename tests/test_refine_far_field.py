"""offboard/refine/far_field.py: far-field spheres cover exactly what the map leaves uncovered in each keyframe, far out
on those pixels' rays with their color; a later keyframe that sees the same far field adds none; the scale term of
refinement leaves them out."""
import numpy as np
import torch

from offboard.refine.far_field import far_field_gaussians, near_field
from offboard.refine.structure import TrainingView, refinement_loss, to_ellipsoids
from onboard.config import RefineConfig
from onboard.geometry.se3 import make_pose
from onboard.splat.gaussians import GaussianMap
from onboard.splat.render import render

from .uncovered_view import CAMERA, wall_on_the_right


def _view(keyframe_id: int, T_world_cam: np.ndarray) -> TrainingView:
    image = torch.zeros(CAMERA.height, CAMERA.width, 3)
    image[..., 2] = 0.9  # a blue sky
    return TrainingView(keyframe_id, CAMERA, image, T_world_cam)


def test_far_field_spheres_cover_what_the_map_leaves_open_and_nothing_else():
    cfg = RefineConfig(far_field_distance_m=1000.0, far_field_stride=4)
    wall = wall_on_the_right()
    with torch.no_grad():
        open_before = render(wall, CAMERA, np.eye(4)).silhouette.numpy() < 0.5
    assert 0.3 < open_before.mean() < 0.7
    far = far_field_gaussians(wall, [_view(3, np.eye(4))], cfg)
    assert len(far) > 0 and far.isotropic
    distance = far.means.detach().norm(dim=1).numpy()
    np.testing.assert_allclose(distance, 1000.0, rtol=1e-5)  # on their rays, from the camera at the origin
    u = CAMERA.fx * far.means[:, 0].detach().numpy() / far.means[:, 2].detach().numpy() + CAMERA.cx
    v = CAMERA.fy * far.means[:, 1].detach().numpy() / far.means[:, 2].detach().numpy() + CAMERA.cy
    assert open_before[v.round().astype(int), u.round().astype(int)].all()  # only where the wall left it open
    np.testing.assert_allclose(far.colors.detach().numpy(), np.tile([0.0, 0.0, 0.9], (len(far), 1)), atol=1e-6)
    assert (far.keyframe_ids == 3).all()
    np.testing.assert_allclose(far.scales.detach().numpy(), 0.5 * 4 * 1000.0 / CAMERA.fx, rtol=1e-5)
    both = wall.select(torch.ones(len(wall), dtype=torch.bool))
    both.add(far)
    with torch.no_grad():
        covered = render(both, CAMERA, np.eye(4)).silhouette.numpy()
    assert (covered > 0.5).mean() > 0.97


def test_a_keyframe_that_sees_the_same_far_field_adds_nothing_and_the_spheres_follow_the_camera():
    cfg = RefineConfig(far_field_distance_m=1000.0, far_field_stride=4)
    wall = wall_on_the_right()
    one = far_field_gaussians(wall, [_view(0, np.eye(4))], cfg)
    two = far_field_gaussians(wall, [_view(0, np.eye(4)), _view(1, np.eye(4))], cfg)
    assert len(two) == len(one) and (two.keyframe_ids == 0).all()
    T = make_pose(np.eye(3), [5.0, 0.0, -3.0])  # the same scene and camera, both moved
    moved = GaussianMap.create((wall.means.detach().numpy() @ T[:3, :3].T) + T[:3, 3], wall.scales.detach()[:, 0],
                               wall.colors.detach(), wall.opacities.detach(), isotropic=True)
    far = far_field_gaussians(moved, [_view(0, T)], cfg)
    np.testing.assert_allclose(far.means.detach().numpy(), one.means.detach().numpy() + T[:3, 3], atol=1e-2)


def test_the_scale_term_leaves_the_far_field_out():
    cfg = RefineConfig(far_field_distance_m=1000.0, far_field_stride=4, scale_warmup=0)
    wall = wall_on_the_right()
    both = wall.select(torch.ones(len(wall), dtype=torch.bool))
    both.add(far_field_gaussians(wall, [_view(0, np.eye(4))], cfg))
    both = to_ellipsoids(both)
    near = near_field(both, torch.zeros(1, 3), cfg)
    assert near.sum() == len(wall) and not near[len(wall):].any()
    image = torch.zeros(CAMERA.height, CAMERA.width, 3)
    color = torch.zeros_like(image)
    photometric = refinement_loss(color, image, both, cfg.model_copy(update={"scale_weight": 0.0}), 10)
    with_term = refinement_loss(color, image, both, cfg, 10, near)
    np.testing.assert_allclose(float((with_term - photometric).detach()), 0.06, rtol=1e-4)  # the wall, not 50 m spheres
