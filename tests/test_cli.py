import json

import numpy as np

from onboard.geometry.se3 import make_pose
from onboard.io.trajectory_files import write_tum
from tools.cli import main


def test_evaluate_writes_report_and_plot(tmp_path, capsys):
    n = 1200
    stamps = np.arange(n, dtype=np.int64) * 100_000_000
    gt = np.array([make_pose(t=[i * 0.5, np.sin(i / 100) * 20, 0]) for i in range(n)])
    est = gt.copy()
    est[:, 0, 3] *= 1.02
    write_tum(tmp_path / "gt.tum", stamps, gt)
    write_tum(tmp_path / "est.tum", stamps, est)
    assert main(["evaluate", str(tmp_path / "est.tum"), "--gt", str(tmp_path / "gt.tum"),
                 "--out", str(tmp_path / "rep")]) == 0
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert rep["poses"]["matched"] == n and rep["ate_m"]["rmse"] > 0.5
    assert 1.0 < rep["kitti"]["translation_pct"] < 2.5
    assert (tmp_path / "rep" / "trajectory.png").stat().st_size > 10_000
    assert "ATE RMSE" in (tmp_path / "rep" / "report.md").read_text()
    assert "ATE RMSE" in capsys.readouterr().out


def test_errors_are_one_clear_line(tmp_path, capsys):
    (tmp_path / "bad.tum").write_text("0 0 0 0 0 0 0 1\n0.1 0 0 0 x 0 0 1\n")
    assert main(["evaluate", str(tmp_path / "bad.tum"), "--gt", str(tmp_path / "bad.tum")]) == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / 'bad.tum'}:2: not a number" in err and "Traceback" not in err
    assert main(["simulate", "--config", str(tmp_path / "missing.yaml")]) == 2
    assert "cannot read config file" in capsys.readouterr().err


def test_simulate_command(tmp_path):
    out = tmp_path / "f.mcap"
    assert main(["simulate", "-o", str(out), "rig.width=96", "rig.height=64", "rig.cx=47.5", "rig.cy=31.5",
                 "rig.fx=60.0", "rig.fy=60.0", "sim.trajectory.num_frames=3"]) == 0
    from onboard.io.mcap_log import McapLogReader

    assert len(McapLogReader(out)) == 3


def test_an_override_a_command_cannot_honour_is_an_error_naming_the_key(tmp_path, capsys):
    assert main(["main", "--out", str(tmp_path), "mavlink.connection=udpout:10.0.0.2:14550"]) == 2
    err = capsys.readouterr().err
    assert "mavlink.connection cannot be overridden in lsg main" in err and "Traceback" not in err
    assert main(["onboard", "--mavlink", "udpout:127.0.0.1:14999", "mavlink.connection=udpout:127.0.0.1:14998"]) == 2
    assert "mavlink.connection is given by --mavlink too" in capsys.readouterr().err
    assert main(["main", "--out", str(tmp_path), "zenoh={listen: ['tcp/0.0.0.0:7447']}"]) == 2
    assert "zenoh.listen cannot be overridden" in capsys.readouterr().err


def test_only_input_errors_are_reported_as_the_users(monkeypatch, capsys):
    """An InputError (any area) is one line and exit 2; any other exception is a bug and keeps its traceback."""
    import pytest

    import tools.cli as cli
    from onboard.errors import InputError
    from onboard.splat.ply import PlyError

    assert issubclass(PlyError, InputError)

    def raises(exc):
        def command(_):
            raise exc
        return command

    monkeypatch.setattr(cli, "_cmd_offboard_check", raises(PlyError("map.ply", "vertex count -1")))
    assert main(["offboard", "check", "x"]) == 2
    assert "map.ply: vertex count -1" in capsys.readouterr().err
    monkeypatch.setattr(cli, "_cmd_offboard_check", raises(ValueError("a bug")))
    with pytest.raises(ValueError, match="a bug"):
        main(["offboard", "check", "x"])
