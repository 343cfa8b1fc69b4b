"""Stereo odometry on simulated flights: poses against ground truth, keyframes, loss and recovery."""
import json
import threading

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


def _paced(odo, frames, rate_hz):
    """Each frame's result, the frames fed at ``rate_hz`` (as live: background keyframes finish between them)."""
    import time

    results, t0 = [], time.perf_counter()
    for i, f in enumerate(frames):
        results.append(odo.process(f))
        time.sleep(max(0.0, t0 + (i + 1) / rate_hz - time.perf_counter()))
    return results


def _relative_error(T_a, T_b):
    d = inverse(T_a) @ T_b
    return float(np.linalg.norm(d[:3, 3])), rotation_angle_deg(d[:3, :3])


@pytest.mark.parametrize("klt_window, detect_scale", [(21, 1.0), (15, 0.625)])  # full scale; kitti.yaml + default
def test_poses_follow_ground_truth_with_keyframes_along_the_way(indoor_frames, klt_window, detect_scale):
    _, frames = indoor_frames
    cfg = _indoor(40, f"odometry.klt_window_px={klt_window}", f"features.detect_scale={detect_scale}")
    odo = StereoOdometry(cfg, initial_pose=frames[0].T_world_cam)
    assert odo.klt.params["winSize"] == (klt_window, klt_window)
    results = _paced(odo, frames, cfg.rig.rate_hz)
    odo.close()
    # every keyframe after the first (adopted or dropped as too old) is counted under the reason it was made for
    assert sum(odo.stats.keyframe_reasons.values()) == odo.stats.keyframes - 1 + odo.stats.keyframes_dropped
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


def test_a_blank_frame_gets_no_pose_and_a_longer_blank_is_a_loss_that_counts(indoor_frames):
    cfg, frames = indoor_frames
    odo = _after(cfg, frames, 10)
    blank = odo.process(_blank(frames[10]))
    # one frame that cannot be posed: no pose to send, the tracker re-anchors at the guess, no reset
    assert blank.method == "untracked" and not blank.posed and blank.reset_counter == 0
    assert _relative_error(frames[10].T_world_cam, blank.T_world_cam)[0] < 0.05
    after = [odo.process(f) for f in frames[11:20]]
    assert after[-1].method == "klt" and after[-1].quality > 0 and all(r.posed for r in after[2:])
    assert odo.reset_counter == 0
    # blank for longer than max_untracked_s (0.25 s, 5 frames at 20 Hz): tracking is lost, counted
    results = [odo.process(_blank(f)) for f in frames[20:27]]
    assert [r.method for r in results][:5] == ["untracked"] * 5 and results[5].method == "lost"
    assert results[5].quality == -1 and results[5].reset_counter == 1
    after = [odo.process(f) for f in frames[27:40]]
    assert after[-1].method == "klt" and after[-1].quality > 0 and after[-1].reset_counter == odo.reset_counter <= 3
    odo.close()


def test_inline_a_blank_frame_is_a_loss_that_reinitialises_and_counts(indoor_frames):
    _, frames = indoor_frames
    cfg = _indoor(40, "odometry.async_keyframes=false")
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
    """ALIKED that takes ``delay`` s more, or fails (``fail``) after its first call: keyframes built in the background
    stay unfinished for a while, or never come."""

    def __init__(self, cfg, delay=0.0, fail=False, delay_first=False):
        from onboard.frontend.features import AlikedExtractor

        self.inner = AlikedExtractor(cfg.features)
        self.delay, self.fail, self.delay_first, self.calls = delay, fail, delay_first, 0

    def extract(self, image, **kw):
        import time

        self.calls += 1
        if self.fail and self.calls > 1:
            raise RuntimeError("injected: no keyframe")
        time.sleep(self.delay if self.calls > 1 or self.delay_first else 0.0)
        return self.inner.extract(image, **kw)


def test_the_first_frame_is_posed_at_once_and_its_learned_keyframe_comes_from_the_background(indoor_frames):
    """Live (async keyframes) the first frame does not wait for ALIKED (here 1 s): a keyframe of its corners, their
    stereo search started from the dense depth, poses it and the next frames, and the learned keyframe follows."""
    _, frames = indoor_frames
    cfg = _indoor(40)
    extractor = _SlowExtractor(cfg, delay=1.0, delay_first=True)
    odo = StereoOdometry(cfg, extractor=extractor, initial_pose=frames[0].T_world_cam)
    results = _paced(odo, frames[:30], cfg.rig.rate_hz)  # the background keyframe is ready within the run
    odo.close()
    assert results[0].method == "init" and results[0].inliers >= 50
    assert max(r.latency_s for r in results) < 0.5  # no frame waited for the 1 s extraction
    assert all(r.method == "klt" and r.quality > 0 and r.reset_counter == 0 for r in results[1:])
    assert extractor.calls >= 1 and odo.stats.keyframes >= 1, "the learned keyframe was built and adopted"
    errors = [_relative_error(f.T_world_cam, r.T_world_cam)[0] for f, r in zip(frames, results)]
    assert max(errors) < 0.05


def test_a_keyframe_that_takes_seconds_never_delays_a_frames_pose(indoor_frames):
    _, frames = indoor_frames
    cfg = _indoor(40, "odometry.max_rotation_deg=0.5")  # a keyframe due within a few frames
    odo = StereoOdometry(cfg, extractor=_SlowExtractor(cfg, delay=2.0, delay_first=True),
                         initial_pose=frames[0].T_world_cam)
    results = [odo.process(f) for f in frames]
    odo.close()
    assert results[0].is_keyframe and all(r.method == "klt" for r in results[1:]), \
        "the first keyframe was started in the background"
    # every frame's pose came from the tracker at once (ALIKED alone now takes 2 s)
    assert max(r.latency_s for r in results) < 0.3
    assert all(r.quality > 0 and r.reset_counter == 0 for r in results)
    errors = [_relative_error(f.T_world_cam, r.T_world_cam)[0] for f, r in zip(frames, results)]
    assert max(errors) < 0.05


class _ThreadCountingKlt:
    """The odometry's KLT tracker, counting its calls per thread (the frame path's: ``frame_calls``)."""

    def __init__(self, inner):
        self.inner, self.frame_thread, self.frame_calls, self.other_calls = inner, threading.current_thread(), 0, 0

    def track(self, *args, **kwargs):
        if threading.current_thread() is self.frame_thread:
            self.frame_calls += 1
        else:
            self.other_calls += 1
        return self.inner.track(*args, **kwargs)


def test_a_keyframe_adopted_late_is_caught_up_in_the_background_not_in_the_frame_path(indoor_frames):
    """A keyframe ready ten frames after its own is KLT-tracked through the frames since by the keyframe worker; the
    frame path tracks each frame once (twice when it retries from the keyframe image), never the whole catch-up."""
    import time

    _, frames = indoor_frames
    cfg = _indoor(40, "odometry.max_rotation_deg=0.5")  # keyframes due every few frames
    odo = StereoOdometry(cfg, extractor=_SlowExtractor(cfg, delay=0.5), initial_pose=frames[0].T_world_cam)
    klt = odo.klt = _ThreadCountingKlt(odo.klt)
    per_frame, results, t0 = [], [], time.perf_counter()
    for i, f in enumerate(frames):
        klt.frame_calls = 0
        results.append(odo.process(f))
        per_frame.append(klt.frame_calls)
        time.sleep(max(0.0, t0 + (i + 1) / cfg.rig.rate_hz - time.perf_counter()))
    odo.close()
    assert odo.stats.keyframes >= 2, "keyframes were built and adopted"
    assert klt.other_calls >= 8, "the keyframe worker tracked the keyframes' points through the frames since"
    assert max(per_frame) <= 3, per_frame  # before: the adopting frame tracked through up to 8 frames (+ its own)
    # a stress (a keyframe every few frames, each 0.5 s late, at 320x240): the tracker's own error stays centimetres
    errors = [_relative_error(f.T_world_cam, r.T_world_cam)[0] for f, r in zip(frames, results)]
    assert all(r.reset_counter == 0 for r in results) and max(errors) < 0.15


def test_the_frame_rate_tracker_alone_keeps_tracking_with_corners_and_sparse_stereo():
    # 6 s of the drone flight at 320x240 where no keyframe after the first ever comes (the extractor fails): the
    # frames are posed by KLT on the first keyframe's corners (or its learned keyframe's points) and on the corners
    # the tracker adds
    cfg = _indoor(120)
    frames = list(StereoSimulator(cfg))
    extractor = _SlowExtractor(cfg, fail=True)
    odo = StereoOdometry(cfg, extractor=extractor, initial_pose=frames[0].T_world_cam)
    results = [odo.process(f) for f in frames]
    odo.close()
    # only the first (from the background) may have come: frames come faster than the rig's rate here, so it may
    # also have been dropped as built too long ago
    assert odo.stats.keyframes + odo.stats.keyframes_dropped <= 1 and extractor.calls > 2, \
        "keyframes were asked for and never came"
    assert odo.stats.stage_s.get("corners", 0) > 0, "the tracker added corners"
    assert all(r.method in ("init", "klt") and r.reset_counter == 0 for r in results)
    path = sum(np.linalg.norm(a.T_world_cam[:3, 3] - b.T_world_cam[:3, 3]) for a, b in zip(frames, frames[1:]))
    errors = [_relative_error(f.T_world_cam, r.T_world_cam) for f, r in zip(frames, results)]
    # stated error: drift within 5 % of the path (and 2 degrees) over the flight
    assert path > 1.0
    assert max(t for t, _ in errors) < 0.05 * path and max(r for _, r in errors) < 2.0


def test_the_keyframe_budget_cuts_back_when_frames_go_missing_and_recovers():
    from onboard.frontend.odometry import KeyframeBudget

    budget = KeyframeBudget(rate_hz=20.0, detect_scale=0.625)
    t = 0
    for gap in (0.05, 0.2, 0.05, 0.05):  # the start: frames missed behind the first (slow) one are no load
        t += int(gap * 1e9)
        budget.observe(t, gap)
    assert budget.level == 0 and budget.share > 0.3
    for _ in range(60):  # every frame arrives
        t += 50_000_000
        budget.observe(t, 0.05)
    assert budget.level == 0 and budget.reasons() == [] and budget.aliked_scale() == 0.625
    for _ in range(30):  # one frame in three arrives: two thirds missing
        t += 150_000_000
        budget.observe(t, 0.15)
    assert budget.level == 2 and budget.aliked_scale() == pytest.approx(0.375) and budget.spacing() == 1.5
    assert "67 % of frames missed" in budget.reasons()[0]
    for _ in range(60):  # all frames again for 3 s: the window empties of missed frames, a calm second after it
        t += 50_000_000
        budget.observe(t, 0.05)
    assert budget.level == 2
    for _ in range(45):  # back down a level per calm second
        t += 50_000_000
        budget.observe(t, 0.05)
    assert budget.level == 0 and budget.changes == 4  # 0 -> 1 -> 2 as the window filled, then 2 -> 1 -> 0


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
