"""``lsg autopilot check`` against a MAVLink peer that answers as an EKF would: exit 0 when it fuses the poses, 1 when
it never does, 2 when no autopilot answers."""
import pytest

from tools.cli import main

from .autopilot_peer import FakeAutopilot
from .conftest import REPO

CONFIG = str(REPO / "configs" / "sim_indoor.yaml")


@pytest.mark.parametrize("fuses,code", [(True, 0), (False, 1)])
def test_the_check_reports_whether_the_ekf_fuses_the_poses(capsys, fuses, code):
    peer = FakeAutopilot(14681 + fuses, fuses=fuses)
    try:
        rc = main(["autopilot", "check", "--connect", f"udpout:127.0.0.1:{14681 + fuses}", "--config", CONFIG,
                   "--seconds", "1.5", "--timeout", "5", "mavlink.set_origin=[47.4, 8.5, 400.0]"])
    finally:
        peer.close()
    out = capsys.readouterr().out
    assert rc == code, out
    assert "autopilot: ArduPilot" in out and "attitude: roll 4.0, pitch -3.0" in out
    assert peer.odometry >= 25 and peer.origin is not None
    if fuses:
        assert "FUSED: the autopilot uses the poses" in out and "using external nav data" in out
    else:
        assert "NOT FUSED" in out and "const pos mode" in out


def test_no_autopilot_exits_2(capsys):
    assert main(["autopilot", "check", "--connect", "udpout:127.0.0.1:14689", "--config", CONFIG, "--seconds", "0.5",
                 "--timeout", "0.5"]) == 2
    assert "no HEARTBEAT from an autopilot" in capsys.readouterr().out
