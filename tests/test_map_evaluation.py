"""offboard/map_evaluation.py: held-out frames are the logged frames between keyframes (never a keyframe), at most N
per submap, posed by their keyframe's optimised pose and the onboard stream's motion since it."""
import numpy as np

from offboard.map_evaluation import held_out_poses
from onboard.geometry.se3 import make_pose, so3_exp


def _stream(n: int) -> np.ndarray:
    return np.stack([make_pose(so3_exp([0, 0, 0.01 * i]), [0.1 * i, 0, 0]) for i in range(n)])


def test_held_out_frames_lie_between_keyframes_and_follow_the_corrected_keyframe():
    stamps = np.arange(40, dtype=np.int64) * 100
    log = _stream(40)
    correction = make_pose(so3_exp([0, 0.02, 0]), [1.0, -2.0, 0.5])
    kf = np.array([0, 10, 20, 30])
    spans = {0: (stamps[kf[:3]], np.stack([correction @ log[k] for k in kf[:3]])),
             1: (stamps[kf[2:]], np.stack([correction @ log[k] for k in kf[2:]]))}
    out = held_out_poses(spans, stamps, log, stride=3, per_submap=4)
    assert [sid for _, sid, _ in out] == [0] * 4 + [1] * 3
    got = {s: T for s, _, T in out}
    assert not set(got) & set(stamps[kf].tolist())  # never a keyframe
    for s, T in got.items():
        np.testing.assert_allclose(T, correction @ log[s // 100], atol=1e-9)  # the stream moved into the optimised frame
    assert all(stamps[0] < s < stamps[30] for s in got)


def test_a_view_is_scored_on_its_render_silhouette_or_on_a_given_mask():
    import torch

    from offboard.map_evaluation import HeldOutView, score_view
    from onboard.geometry.camera import PinholeIntrinsics
    from onboard.splat.gaussians import GaussianMap

    camera = PinholeIntrinsics(40.0, 40.0, 19.5, 14.5, 40, 30)
    ys, xs = np.mgrid[-0.4:0.4:9j, -0.1:0.6:8j]  # a gray wall over the right part of the view, 2 m ahead
    means = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, 2.0)], 1)
    wall = GaussianMap.create(means, np.full(len(means), 0.08), np.full((len(means), 3), 0.5),
                              np.full(len(means), 0.99), isotropic=True)
    empty = HeldOutView(0, 0, camera, torch.zeros(30, 40, 3), np.eye(4))
    own, render = score_view(wall, empty)
    assert 0.2 < own.coverage < 0.8 and render.shape == (30, 40, 3)
    image = torch.from_numpy(render.astype(np.float32) / 255)
    image[:, :20] += 0.1  # the left half 0.1 off (PSNR 20 dB there), the right half as rendered (to rounding)
    view = HeldOutView(0, 0, camera, image.clamp(0, 1), np.eye(4))
    left = np.zeros((30, 40), bool)
    left[:, :20] = True
    right_only, _ = score_view(wall, view, ~left)
    left_only, _ = score_view(wall, view, left)
    assert right_only.psnr > 45 and abs(left_only.psnr - 20.0) < 0.5
    assert left_only.coverage == 0.5 and np.array_equal(left_only.mask, left)
    assert np.isnan(score_view(wall, view, np.zeros((30, 40), bool))[0].psnr)
