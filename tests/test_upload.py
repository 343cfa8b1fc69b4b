"""Closed submaps to the ground over real Zenoh sessions on loopback: announced, fetched in chunks, verified and
acknowledged; the receiver killed (SIGKILL) and the link dropped mid-transfer, both resumed; the received flight is
the drone's, byte for byte."""
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

from offboard.receive import FlightReceiver
from onboard.config import ZenohConfig
from onboard.runtime.transport import open_session
from onboard.runtime.upload import SubmapUploader, store_keys
from onboard.submap.format import read_flight, validate_flight
from onboard.submap.store import SubmapStore, open_flight, read_acknowledged

from .conftest import REPO
from .submap_fixtures import flight_config, make_submap

PREFIX = "t-upload"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Drone:
    """The onboard side: a Zenoh session listening on ``port`` and the uploader of ``flight_dir``."""

    def __init__(self, port, flight_dir, cfg):
        self.session = open_session(ZenohConfig(listen=[f"tcp/127.0.0.1:{port}"], realtime_priority=None))
        self.uploader = SubmapUploader(self.session, PREFIX, flight_dir, cfg.store, poll_s=0.1)

    def close(self):
        self.uploader.close()
        self.session.close()


def _files(folder):
    """The flight's files; the drone's own bookkeeping (acknowledgements, resets, a replace in progress) left out."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name not in ("uploaded.json", "resets.json") and not p.name.endswith(".partial")}


@pytest.fixture
def flight(tmp_path):
    cfg = flight_config("store.upload_max_mbps=2", "store.upload_chunk_kb=8")
    onboard = tmp_path / "onboard"
    open_flight(onboard, cfg)
    store = SubmapStore(onboard, cfg.store)
    for i in range(2):
        store.write(make_submap(i, keyframes=3, gaussians=2500, first_keyframe=2 * i))
    return cfg, onboard, store


def test_submaps_are_announced_and_the_received_flight_is_the_drones(flight, tmp_path):
    cfg, onboard, store = flight
    port = _free_port()
    drone = Drone(port, onboard, cfg.model_copy(update={"store": cfg.store.model_copy(update={"upload_max_mbps": 0})}))
    ground = open_session(ZenohConfig(connect=[f"tcp/127.0.0.1:{port}"], realtime_priority=None))
    try:
        announced = []
        sub = ground.declare_subscriber(store_keys(PREFIX)["announce"],
                                        lambda s: announced.append(json.loads(s.payload.to_bytes())))
        time.sleep(0.5)
        store.write(make_submap(2, first_keyframe=4))
        store.finish()
        receiver = FlightReceiver(ground, PREFIX, tmp_path / "ground", chunk_kb=8)
        assert receiver.run(retry_s=0.1, give_up_s=20)
        t0 = time.monotonic()
        while 2 not in [a["id"] for a in announced] and time.monotonic() - t0 < 5:
            time.sleep(0.05)
        assert 2 in [a["id"] for a in announced]  # written while the ground listened: announced
        assert all(a["flight_id"] == read_flight(onboard)["flight_id"] for a in announced)
        assert _files(tmp_path / "ground") == _files(onboard)
        assert [m.submap_id for m in validate_flight(tmp_path / "ground", with_images=True)] == [0, 1, 2]
        while read_acknowledged(onboard) != {0, 1, 2} and time.monotonic() - t0 < 10:
            time.sleep(0.05)
        assert read_acknowledged(onboard) == {0, 1, 2}  # the disk budget may now remove them
        # a file the flight does not list is refused
        replies = list(ground.get(f"{store_keys(PREFIX)['file']}?path=flight.json;offset=0;length=10", timeout=5))
        assert replies and replies[0].err is not None and b"not in a listed submap" in replies[0].err.payload.to_bytes()
        sub.undeclare()
    finally:
        ground.close()
        drone.close()


def _incoming_bytes(out):
    return sum(p.stat().st_size for p in (out / ".incoming").rglob("*") if p.is_file()) if (out / ".incoming").exists() \
        else 0


def _bytes_so_far(out):
    """All bytes under out, read while the receiver writes there: counted again when a file is renamed meanwhile."""
    while True:
        try:
            return sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) if out.exists() else 0
        except FileNotFoundError:
            continue


def test_the_receiver_killed_and_the_link_dropped_mid_transfer_resume(flight, tmp_path):
    cfg, onboard, store = flight
    store.write(make_submap(2, keyframes=3, gaussians=2500, first_keyframe=4))
    store.finish()
    total = sum(len(d) for d in _files(onboard).values())
    port = _free_port()
    out = tmp_path / "ground"
    drone = Drone(port, onboard, cfg)  # capped at 2 Mbit/s: ~250 kB/s
    # 1. the receiving side, as the CLI, killed with SIGKILL once it has part of the flight
    cmd = [sys.executable, "-m", "tools.cli", "offboard", "receive", "--connect", f"tcp/127.0.0.1:{port}",
           "--prefix", PREFIX, "--out", str(out), "--chunk-kb", "8", "--retry", "0.2"]
    receiver_cli = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        t0 = time.monotonic()
        while _bytes_so_far(out) < total / 4:
            assert time.monotonic() - t0 < 60 and receiver_cli.poll() is None
            time.sleep(0.05)
    finally:
        os.kill(receiver_cli.pid, signal.SIGKILL)
        receiver_cli.wait(10)
    kept = _incoming_bytes(out) + sum(len(d) for d in _files(out).values())
    assert 0 < kept < total
    # 2. restarted; mid-transfer the drone's link goes down and comes back
    ground = open_session(ZenohConfig(connect=[f"tcp/127.0.0.1:{port}"], realtime_priority=None))
    messages = []
    receiver = FlightReceiver(ground, PREFIX, out, chunk_kb=8, timeout_s=1.0, progress=messages.append)
    result = {}
    worker = threading.Thread(target=lambda: result.update(done=receiver.run(retry_s=0.2, give_up_s=30)))
    worker.start()
    try:
        time.sleep(0.6)
        drone.close()  # the link drops
        time.sleep(1.5)
        drone = Drone(port, onboard, cfg)  # and comes back
        worker.join(60)
        assert result.get("done") is True
        assert any(m.startswith("link down") for m in messages) and "link up again" in messages
        assert _files(out) == _files(onboard)
        assert receiver.bytes_received < total  # it went on from what was there, not from the start
        assert not any(p.is_file() for p in (out / ".incoming").rglob("*"))
    finally:
        ground.close()
        drone.close()
