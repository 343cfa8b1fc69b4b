"""offboard/refine/keypoint_seeds.py: spheres at the keypoints' stereo points exactly where the map leaves a keyframe
uncovered, with the image's color there and the configured footprint; none past the depth limit, none from NaN
points, none twice for two keyframes that see the same points."""
import numpy as np
import torch

from offboard.refine.keypoint_seeds import keypoint_gaussians
from offboard.refine.structure import TrainingView
from onboard.config import RefineConfig
from onboard.geometry.se3 import make_pose
from onboard.splat.render import render

from .uncovered_view import CAMERA, wall_on_the_right


def _keypoints() -> np.ndarray:
    """A grid of points 3 m ahead over the whole view (camera frame)."""
    ys, xs = np.mgrid[-1.5:1.5:7j, -2.1:2.1:9j]
    return np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, 3.0)], 1)


def _view(keyframe_id: int, points_cam: np.ndarray, T_world_cam: np.ndarray = np.eye(4)) -> TrainingView:
    image = torch.zeros(CAMERA.height, CAMERA.width, 3)
    image[..., 1] = 0.7  # green everywhere
    return TrainingView(keyframe_id, CAMERA, image, T_world_cam, points_cam)


def test_keypoints_seed_spheres_only_where_the_map_leaves_the_view_open():
    cfg = RefineConfig(keypoint_seed_radius_px=4.0)
    wall = wall_on_the_right()
    points = _keypoints()
    with torch.no_grad():
        open_before = render(wall, CAMERA, np.eye(4)).silhouette.numpy() < 0.5
    uv = np.rint(CAMERA.project(points)).astype(int)
    expected = points[open_before[uv[:, 1], uv[:, 0]]]
    assert 0 < len(expected) < len(points)
    seeds = keypoint_gaussians(wall, [_view(5, points)], cfg)
    assert len(seeds) == len(expected) and seeds.isotropic
    got = seeds.means.detach().numpy()
    np.testing.assert_allclose(got[np.lexsort(got.T)], expected[np.lexsort(expected.T)], atol=1e-6)
    np.testing.assert_allclose(seeds.colors.detach().numpy(), np.tile([0.0, 0.7, 0.0], (len(seeds), 1)), atol=1e-6)
    np.testing.assert_allclose(seeds.scales.detach().numpy(), 4.0 * 3.0 / CAMERA.fx, rtol=1e-5)
    assert (seeds.keyframe_ids == 5).all()


def test_an_empty_map_seeds_every_keypoint_in_view_at_its_world_point():
    pose = make_pose(np.eye(3), np.array([1.0, -2.0, 0.5]))
    empty = wall_on_the_right().select(torch.zeros(len(wall_on_the_right()), dtype=torch.bool))
    points = _keypoints()
    seeds = keypoint_gaussians(empty, [_view(0, points, pose)], RefineConfig())
    inside = CAMERA.project(points)
    inside = (inside[:, 0] >= 0) & (inside[:, 0] < CAMERA.width - 0.5) & (inside[:, 1] >= 0) & \
        (inside[:, 1] < CAMERA.height - 0.5)
    assert len(seeds) == inside.sum()
    np.testing.assert_allclose(np.sort(seeds.means.detach().numpy()[:, 0]), np.sort(points[inside, 0] + 1.0),
                               atol=1e-6)


def test_far_nan_and_already_seeded_points_add_nothing():
    cfg = RefineConfig(keypoint_seed_max_depth_m=30.0)
    wall = wall_on_the_right()
    far = _keypoints() * np.array([1.0, 1.0, 12.0])  # 36 m ahead
    nan = np.full((4, 3), np.nan)
    assert len(keypoint_gaussians(wall, [_view(0, far), _view(1, nan), _view(2, np.zeros((0, 3)))], cfg)) == 0
    once = keypoint_gaussians(wall, [_view(0, _keypoints())], cfg)
    twice = keypoint_gaussians(wall, [_view(0, _keypoints()), _view(1, _keypoints())], cfg)
    assert len(twice) == len(once) and (twice.keyframe_ids == 0).all()
