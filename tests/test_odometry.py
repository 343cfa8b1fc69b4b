"""Stereo odometry on simulated flights: poses against ground truth, keyframes, loss and recovery."""
import json

import numpy as np
import pytest

from onboard.config import load_config
from onboard.frontend.odometry import StereoOdometry
from onboard.geometry.se3 import inverse, rotation_angle_deg
from tools.run_odometry import run_odometry
from tools.sim.simulator import StereoSimulator

from .conftest import REPO


def _indoor(frames: int, *extra: str):
    """The indoor flight at 320x240 (focal length halved), ``frames`` frames."""
    return load_config(REPO / "configs" / "sim_indoor.yaml",
                       ["rig.width=320", "rig.height=240", "rig.cx=159.5", "rig.cy=119.5", "rig.fx=190.0",
                        "rig.fy=190.0", "stereo.num_disparities=64", "sim.trajectory.start_s=10.0", f"sim.trajectory.num_frames={frames}", *extra])


@pytest.fixture(scope="module")
def indoor_frames():
    cfg = _indoor(40)
    return cfg, list(StereoSimulator(cfg))


def _blank(frame):
    """``frame`` with both images black (nothing to track)."""
    return type(frame)(frame.index, frame.stamp_ns, np.zeros_like(frame.left), np.zeros_like(frame.right),
                       frame.calibration)


def _after(cfg, frames, n):
    """An odometry that has processed the first ``n`` frames."""
    odo = StereoOdometry(cfg, initial_pose=frames[0].T_world_cam)
    for f in frames[:n]:
        odo.process(f)
    return odo


def _relative_error(T_a, T_b):
    d = inverse(T_a) @ T_b
    return float(np.linalg.norm(d[:3, 3])), rotation_angle_deg(d[:3, :3])


@pytest.mark.parametrize("klt_window, detect_scale", [(21, 1.0), (15, 0.625)])  # full scale; kitti.yaml + default
def test_poses_follow_ground_truth_with_keyframes_along_the_way(indoor_frames, klt_window, detect_scale):
    _, frames = indoor_frames
    cfg = _indoor(40, f"odometry.klt_window_px={klt_window}", f"features.detect_scale={detect_scale}")
    odo = StereoOdometry(cfg, initial_pose=frames[0].T_world_cam)
    assert odo.klt.params["winSize"] == (klt_window, klt_window)
    results = [odo.process(f) for f in frames]
    odo.close()
    # every keyframe after the first is counted under the reason it was made for
    assert sum(odo.stats.keyframe_reasons.values()) == odo.stats.keyframes - 1
    assert set(odo.stats.keyframe_reasons) <= {"few tracked", "tracked ratio", "translation", "rotation", "weak klt"}
    assert results[0].method == "init" and results[0].is_keyframe
    assert sum(r.is_keyframe for r in results) >= 2, "the flight moves far enough for a second keyframe"
    assert {r.method for r in results[1:]} <= {"klt", "keyframe", "gicp"}
    errors = [_relative_error(f.T_world_cam, r.T_world_cam) for f, r in zip(frames, results)]
    path = sum(np.linalg.norm(a.T_world_cam[:3, 3] - b.T_world_cam[:3, 3]) for a, b in zip(frames, frames[1:]))
    assert path > 0.5
    assert max(t for t, _ in errors) < 0.03 * path + 0.01
    assert max(r for _, r in errors) < 1.0
    assert all(r.reset_counter == 0 and 0 < r.quality <= 1 for r in results)


def test_a_blank_frame_is_a_loss_that_reinitialises_and_counts(indoor_frames):
    cfg, frames = indoor_frames
    odo = _after(cfg, frames, 10)
    lost = odo.process(_blank(frames[10]))
    assert lost.method == "lost" and lost.quality == -1 and lost.reset_counter == 1
    # the constant-velocity guess keeps the pose near the truth across the lost frame
    assert _relative_error(frames[10].T_world_cam, lost.T_world_cam)[0] < 0.05
    # tracking resumes from the next frame (the blank keyframe has no points: the next is lost too, then recovered)
    after = [odo.process(f) for f in frames[11:20]]
    assert after[-1].method in {"klt", "keyframe"} and after[-1].quality > 0
    assert after[-1].reset_counter == odo.reset_counter <= 3


def test_dropped_frames_widen_the_guess_and_the_allowed_step_by_their_time(indoor_frames):
    _, frames = indoor_frames
    # 0.1 m per frame interval: the six intervals from frame 9 to 16 move more than that (keyframes built in
    # line: what frame 16 is posed by does not depend on thread timing)
    cfg = _indoor(40, "odometry.max_step_m=0.1", "odometry.async_keyframes=false")
    moved = np.linalg.norm(frames[16].T_world_cam[:3, 3] - frames[9].T_world_cam[:3, 3])
    assert 0.1 < moved < 0.6
    odo = _after(cfg, frames, 10)
    # frames 10-15 never arrive: frame 16 is a step of six intervals, tracked, not a jump
    r = odo.process(frames[16])
    assert r.method != "lost" and _relative_error(frames[16].T_world_cam, r.T_world_cam)[0] < 0.03
    odo.close()
    # a blank frame after the gap is lost: its pose is the guess, carried over the six intervals
    odo = _after(cfg, frames, 10)
    lost = odo.process(_blank(frames[16]))
    assert lost.method == "lost"
    assert _relative_error(frames[16].T_world_cam, lost.T_world_cam)[0] < 0.25 * moved
    odo.close()


class _SlowExtractor:
    """ALIKED that takes 0.6 s more: a keyframe being built in the background stays unfinished for a while."""

    def __init__(self, cfg):
        from onboard.frontend.features import AlikedExtractor

        self.inner = AlikedExtractor(cfg.features)

    def extract(self, image, **kw):
        import time

        time.sleep(0.6)
        return self.inner.extract(image, **kw)


@pytest.mark.parametrize("wait_tracked, waits", [(0, False), (100_000, True)])
def test_frames_wait_for_a_background_keyframe_only_under_wait_tracked(indoor_frames, wait_tracked, waits):
    _, frames = indoor_frames
    cfg = _indoor(40, "odometry.max_rotation_deg=0.5", f"odometry.wait_tracked={wait_tracked}")
    odo = StereoOdometry(cfg, extractor=_SlowExtractor(cfg), initial_pose=frames[0].T_world_cam)
    odo.process(frames[0])
    # the flight turns: a keyframe is due within a few frames; its frame goes out at its KLT pose, flagged as a
    # keyframe, while the keyframe is built in the background
    started = None
    for i, f in enumerate(frames[1:12], 1):
        r = odo.process(f)
        if r.method == "klt" and r.is_keyframe:
            started = i
            break
    assert started is not None, "no background keyframe was started"
    r = odo.process(frames[started + 1])
    odo.close()
    assert (r.latency_s > 0.3) == waits
    assert r.quality > 0


def test_run_writes_tum_kitti_and_a_report(tmp_path, indoor_frames):
    cfg, frames = indoor_frames
    summary = run_odometry(frames[:15], cfg, tmp_path, name="indoor-15")
    tum = np.loadtxt(tmp_path / "trajectory.tum")
    kitti = np.loadtxt(tmp_path / "trajectory_kitti.txt")
    assert tum.shape == (15, 8) and kitti.shape == (15, 12)
    assert len((tmp_path / "frames.jsonl").read_text().splitlines()) == 15
    assert json.loads((tmp_path / "summary.json").read_text())["frames"] == 15
    assert summary["ate_rmse_m"] < 0.02
    assert (tmp_path / "report" / "report.md").is_file()
    assert summary["latency"]["other_frames"]["p50_ms"] > 0


def test_lsg_odometry_runs_on_a_real_euroc_folder(tmp_path, capsys):
    from tools.cli import main

    from .conftest import EUROC_MICRO

    assert main(["odometry", str(EUROC_MICRO), "--config", str(REPO / "configs" / "euroc.yaml"),
                 "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "3 frames" in out and "ATE RMSE" in out
    assert len(np.loadtxt(tmp_path / "trajectory.tum")) == 3


def test_lsg_odometry_takes_overrides_after_its_options(tmp_path, capsys):
    from tools.cli import main

    assert main(["odometry", "sim", "--config", str(REPO / "configs" / "sim_indoor.yaml"), "--out", str(tmp_path),
                 "rig.width=320", "rig.height=240", "rig.cx=159.5", "rig.cy=119.5", "rig.fx=190.0", "rig.fy=190.0",
                 "stereo.num_disparities=64", "sim.trajectory.num_frames=4"]) == 0
    assert len(np.loadtxt(tmp_path / "trajectory.tum")) == 4


def test_lsg_odometry_on_a_config_without_simulator_is_a_clear_error(tmp_path, capsys):
    from tools.cli import main

    assert main(["odometry", "sim", "--config", str(REPO / "configs" / "euroc.yaml"), "--out", str(tmp_path)]) == 2
    assert "has no sim: section" in capsys.readouterr().err
