"""The flight folder on the drone: created and resumed, the disk budget removing acknowledged submaps only, and a
writer killed mid-write (SIGKILL) leaving a store that reads."""
import json
import multiprocessing
import os
import signal
import time

import pytest

from onboard.submap.format import read_flight, validate_flight, write_submap
from onboard.submap.store import (SubmapStore, note_reset_counter, open_flight, read_acknowledged,
                                  write_acknowledged)

from .submap_fixtures import flight_config, make_submap


def test_a_new_flight_then_a_resumed_one(tmp_path):
    cfg = flight_config()
    start = open_flight(tmp_path, cfg)
    assert not start.resumed and start.first_submap == 0 and start.reset_offset == 0
    store = SubmapStore(tmp_path, cfg.store)
    for i in range(2):
        assert store.write(make_submap(i))
    note_reset_counter(tmp_path, 4)
    again = open_flight(tmp_path, cfg)  # the process restarted
    assert again.resumed and again.flight_id == start.flight_id and again.first_submap == 2
    assert again.reset_offset == 5  # above the last reset_counter sent
    flight = read_flight(tmp_path)
    assert [s["origin"] for s in flight["segments"]] == ["start", "resume"]
    assert flight["segments"][1]["first_submap"] == 2 and flight["rig"]["name"] == "sim-indoor"
    assert [m.submap_id for m in validate_flight(tmp_path)] == [0, 1]


def test_the_disk_budget_removes_acknowledged_submaps_only(tmp_path, caplog):
    size = len(make_submap(0).keyframes.to_bytes())  # about a third of a submap's bytes
    cfg = flight_config(f"store.max_disk_mb={(9 * size) / 2 ** 20}")
    open_flight(tmp_path, cfg)
    store = SubmapStore(tmp_path, cfg.store)
    assert store.write(make_submap(0)) and store.write(make_submap(1))
    # full: nothing acknowledged -> written without images, then not at all; never an unacknowledged one removed
    for i in (2, 3, 4):
        store.write(make_submap(i))
    assert (tmp_path / "submap_0000").is_dir() and (tmp_path / "submap_0001").is_dir()
    assert store.counts["removed_acknowledged"] == 0 and store.counts["not_written"] >= 1
    assert store.counts["written_without_images"] >= 1 and "not written" in caplog.text
    write_acknowledged(tmp_path, {0})  # the ground has submap 0
    assert store.write(make_submap(5))
    assert not (tmp_path / "submap_0000").exists() and (tmp_path / "submap_0001").is_dir()
    assert store.counts["removed_acknowledged"] == 1
    entries = {e["id"]: e for e in read_flight(tmp_path)["submaps"]}
    assert entries[0]["on_disk"] is False and entries[5]["on_disk"] is True
    assert store.bytes_on_disk() <= cfg.store.max_disk_mb * 2 ** 20
    validate_flight(tmp_path)  # what is listed on disk all reads


def test_acknowledged_ids_survive_garbage(tmp_path):
    (tmp_path / "uploaded.json").write_text("{not json")
    assert read_acknowledged(tmp_path) == set()
    write_acknowledged(tmp_path, {3, 1})
    assert read_acknowledged(tmp_path) == {1, 3}


def _write_forever(flight_dir, ready):
    cfg = flight_config("store.max_disk_mb=100000")
    store = SubmapStore(flight_dir, cfg.store)
    i = store.next_submap_id
    ready.set()
    while True:
        store.write(make_submap(i, keyframes=6, gaussians=20000, image_size=(320, 240)))
        i += 1


@pytest.mark.parametrize("delay_s", [0.35, 0.8, 1.3])
def test_a_writer_killed_mid_write_leaves_a_readable_store(tmp_path, delay_s):
    open_flight(tmp_path, flight_config())
    ctx = multiprocessing.get_context("spawn")
    ready = ctx.Event()
    writer = ctx.Process(target=_write_forever, args=(tmp_path, ready))
    writer.start()
    assert ready.wait(60)
    time.sleep(delay_s)
    os.kill(writer.pid, signal.SIGKILL)
    writer.join(10)
    before = {e["id"] for e in read_flight(tmp_path)["submaps"]}
    start = open_flight(tmp_path, flight_config())  # the restart: staging removed, a renamed-but-unlisted one listed
    submaps = validate_flight(tmp_path, with_images=True)
    ids = [m.submap_id for m in submaps]
    assert ids == sorted(set(ids)) and set(before) <= set(ids)
    assert start.first_submap == (max(ids) + 1 if ids else 0)
    assert not list(tmp_path.glob(".*staging"))
    assert json.loads((tmp_path / "flight.json").read_text())["segments"][-1]["origin"] == "resume"
