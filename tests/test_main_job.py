"""The README's main job end to end on a short, small flight: render -> Zenoh -> `lsg onboard` (a child
process, stopped by SIGTERM) -> MAVLink -> evaluation."""
import json

from tools.cli import main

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
