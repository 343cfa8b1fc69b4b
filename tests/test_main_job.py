"""The README's main job end to end on a short, small flight: render -> Zenoh -> `lsg onboard` (a child
process, stopped by SIGTERM) -> MAVLink -> evaluation."""
import json

import numpy as np

from onboard.geometry.se3 import make_pose
from tools.cli import main
from tools.main_job import keyframe_ate

from .conftest import REPO

SMALL = ["rig.width=320", "rig.height=240", "rig.cx=159.5", "rig.cy=119.5", "rig.fx=190.0", "rig.fy=190.0",
         "stereo.num_disparities=64", "sim.trajectory.start_s=10.0", "sim.trajectory.num_frames=40",
         "runtime.queue_frames=40"]


def test_main_job_runs_end_to_end_and_reports(tmp_path, capsys):
    out = tmp_path / "main"
    assert main(["main", "--config", str(REPO / "configs" / "sim_indoor.yaml"), "--out", str(out), *SMALL]) == 0
    printed = capsys.readouterr().out
    for step in ("[1/5]", "[2/5]", "[3/5]", "[4/5]", "[5/5]", "ATE RMSE", "latency frame published",
                 "longest gap between poses", "pose age when sent"):
        assert step in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames_published"] == 40
    assert summary["odometry_received"] + summary["frames_dropped"] + summary["withheld_stale"] == 40
    assert summary["odometry_received"] >= 30
    assert summary["ate_rmse_m"] < 0.05
    assert summary["latency_ms"]["p50"] > 0
    assert 0 < summary["pose_age_ms"]["p50"] <= summary["pose_age_ms"]["max"] <= 300  # older ones are withheld
    assert summary["longest_gap_ms"] >= 1000 / 20 * 0.5 and summary["tracker_ms_p50"] > 0
    # SIGTERM closed the onboard flight log properly
    assert (out / "onboard.mcap").is_file() and not (out / "onboard.mcap.partial").exists()
    assert (out / "report" / "report.md").is_file()
    # the onboard process left a complete flight folder, every submap valid, and the summary lists them
    flight = summary["flight"]
    assert flight["complete"] and len(flight["submaps"]) >= 1 and flight["submaps"][0]["gaussians"] > 0
    assert "| flight folder |" in printed and "all valid" in printed
    # the mapping keyframes' own ATE, odometry alone and kept, from the folder (from three keyframes on)
    keyframes = sum(sm["keyframes"] for sm in flight["submaps"]) - (len(flight["submaps"]) - 1)
    k = flight["keyframe_ate_m"]
    assert (k is None) == (keyframes < 3) and "mapping keyframes' ATE" in printed
    if k is not None:
        assert k["keyframes"] == keyframes and 0 < k["odometry"] < 0.05 and 0 < k["kept"] < 0.05
    # a second run reuses the rendered flight, also with the estimator's settings changed
    assert main(["main", "--config", str(REPO / "configs" / "sim_indoor.yaml"), "--out", str(out), *SMALL,
                 "gs.live_backlog=3"]) == 0
    assert "reused" in capsys.readouterr().out


def test_the_rendered_flight_depends_on_the_rig_and_the_simulation_only():
    from onboard.config import load_config
    from tools.main_job import _config_digest

    config = REPO / "configs" / "sim_indoor.yaml"
    base = _config_digest(load_config(config))
    assert _config_digest(load_config(config, ["mapping.iterations=7", "refine.iterations=5"])) == base
    assert _config_digest(load_config(config, ["sim.seed=5"])) != base
    assert _config_digest(load_config(config, ["rig.fx=400.0"])) != base


def test_an_onboard_process_that_dies_at_start_is_reported_at_once(tmp_path):
    import time

    import pytest

    from tools.main_job import OnboardSubprocess

    onboard = OnboardSubprocess(str(REPO / "configs" / "sim_indoor.yaml"),
                                ["gs.enabled=false", f"features.models_dir={tmp_path / 'no-models'}"],
                                tmp_path / "onboard.mcap", "udpout:127.0.0.1:14598", "tcp/127.0.0.1:17498", echo=False)
    t = time.monotonic()
    with pytest.raises(RuntimeError, match=r"did not start \(exit code [1-9]"):
        onboard.wait_ready(120)
    assert time.monotonic() - t < 30  # not the whole 120 s


class _Database:  # the two pose arrays and stamps of a submap's keyframe database
    def __init__(self, stamps_ns, T_odometry, T_world_cam):
        self.stamps_ns, self.T_odometry, self.T_world_cam = stamps_ns, T_odometry, T_world_cam


def test_keyframe_ate_compares_odometry_and_kept_poses_counting_a_boundary_keyframe_once():
    rng = np.random.default_rng(0)
    stamps = np.arange(10, dtype=np.int64) * 10**8
    truth = np.stack([make_pose(np.eye(3), np.array([0.5 * i, 0.1 * i * i, 0.0])) for i in range(10)])
    noisy = truth.copy()
    noisy[:, :3, 3] += rng.normal(0, 0.02, (10, 3))
    # two submaps sharing keyframe 5; kept: the true poses, odometry: noisy ones
    dbs = [_Database(stamps[:6], noisy[:6], truth[:6]), _Database(stamps[5:], noisy[5:], truth[5:])]
    k = keyframe_ate(dbs, (stamps, truth))
    assert k["keyframes"] == 10 and k["kept"] < 1e-9 and 0.01 < k["odometry"] < 0.05
    assert keyframe_ate([_Database(stamps[:2], noisy[:2], truth[:2])], (stamps, truth)) is None
