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
