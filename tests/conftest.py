"""Shared fixtures: small simulator configs and recorded logs, built once per session."""
from __future__ import annotations

import os
import threading
from pathlib import Path

import pytest

from onboard.config import load_config

REPO = Path(__file__).resolve().parent.parent


def may_use_fifo() -> bool:
    """Whether this process may make a thread SCHED_FIFO (root, CAP_SYS_NICE or an RLIMIT_RTPRIO)."""
    out: list[bool] = []

    def probe():
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            out.append(True)
        except (PermissionError, AttributeError):
            out.append(False)

    t = threading.Thread(target=probe)  # a throw-away thread: its policy ends with it
    t.start()
    t.join()
    return out[0]
DATA = Path(__file__).resolve().parent / "data"
EUROC_MICRO = DATA / "euroc_v101_micro"

SMALL_RIG = ["rig.width=160", "rig.height=120", "rig.cx=79.5", "rig.cy=59.5"]


def small_sim_config(name: str = "sim_indoor", frames: int = 6, extra: tuple[str, ...] = ()):
    """A simulator config at 160x120 (focal length scaled too) with few frames."""
    cfg = load_config(REPO / "configs" / f"{name}.yaml")
    f = cfg.rig.fx * 160 / cfg.rig.width
    return load_config(REPO / "configs" / f"{name}.yaml",
                       [*SMALL_RIG, f"rig.fx={f}", f"rig.fy={f}", f"sim.trajectory.num_frames={frames}", *extra])


@pytest.fixture(scope="session")
def indoor_cfg():
    return small_sim_config("sim_indoor", 6)


@pytest.fixture(scope="session")
def urban_cfg():
    return small_sim_config("sim_urban", 4, ("sim.trajectory.start_s=20.0",))


@pytest.fixture(scope="session")
def indoor_log(tmp_path_factory, indoor_cfg):
    from tools.sim.simulator import record_simulation

    path = tmp_path_factory.mktemp("sim") / "indoor.mcap"
    record_simulation(indoor_cfg, path)
    return path


@pytest.fixture(scope="session")
def loop_flight(tmp_path_factory):
    """The small simulated flight folder with a revisit (tests/loop_flight.py): (folder, {'ground_truth', 'cfg'})."""
    from .loop_flight import build_loop_flight

    folder = tmp_path_factory.mktemp("loop_flight") / "flight"
    return folder, build_loop_flight(folder)
