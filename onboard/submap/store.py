"""The flight folder on the drone: opened (or resumed) at start, closed submaps written into it under a disk budget.

Writers, one per file: the store (in the mapping process) writes the submap folders and ``flight.json``; the uploader
(in the onboard process) writes ``uploaded.json``, the ids the ground acknowledged; the estimator writes
``resets.json``, the last ``reset_counter`` it sent (so that a resumed flight starts above it). Those two are the
drone's own bookkeeping and are not uploaded.

Disk budget (``store.max_disk_mb``): before a submap is written, acknowledged submaps are removed, oldest first
(never one the ground has not confirmed); if it still does not fit, it is written without its keyframe images; if
even that does not fit, it is not written. Each step is logged and counted in :meth:`SubmapStore.status`.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from ..config import Config, StoreConfig
from ..io.atomic import replace_file
from .format import (FLIGHT_FILE, FlightFormatError, Submap, new_flight, parse_json, read_flight, read_json,
                     read_manifest, sha256, submap_files, submap_folder, write_flight, write_submap)

log = logging.getLogger(__name__)

UPLOADED_FILE = "uploaded.json"
RESETS_FILE = "resets.json"


@dataclass(frozen=True)
class FlightStart:
    """How a flight folder was opened: flight_id; resumed: it held a flight already (this is a new segment, with a new
    odometry origin); first_submap: the id of the segment's first submap; reset_offset: what the estimator adds to
    its ``reset_counter`` (above the last one sent before the restart)."""

    flight_id: str
    resumed: bool
    first_submap: int
    reset_offset: int
    recovered: tuple[int, ...] = ()


def _utc_now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def open_flight(flight_dir: str | Path, cfg: Config) -> FlightStart:
    """Create the flight folder, or resume the flight in it: half-written submap folders are removed, complete ones
    missing from ``flight.json`` (a crash between the two renames) are listed again, and a new segment is noted."""
    flight_dir = Path(flight_dir)
    flight_dir.mkdir(parents=True, exist_ok=True)
    for staging in flight_dir.glob(".submap_*.staging"):
        log.warning("flight folder: removing %s (a submap a crash left half-written)", staging.name)
        shutil.rmtree(staging, ignore_errors=True)
    resumed = (flight_dir / FLIGHT_FILE).exists()
    if resumed:
        flight = read_flight(flight_dir)
    else:
        flight = new_flight(uuid.uuid4().hex[:12], _utc_now(), cfg.rig.model_dump(mode="json"),
                            cfg.model_dump(mode="json", exclude={"source"}))
    listed = {e["id"] for e in flight["submaps"]}
    recovered = []
    for folder in sorted(flight_dir.glob("submap_*")):
        suffix = folder.name[len("submap_"):]
        if not suffix.isdigit() or int(suffix) in listed or folder.name != submap_folder(int(suffix)):
            continue
        try:
            manifest = read_manifest(folder)
            entry = _entry_of(folder, manifest)
        except FlightFormatError as e:
            log.warning("flight folder: %s is not listed and not valid (%s): left as it is", folder.name, e)
            continue
        flight["submaps"].append(entry)
        recovered.append(entry["id"])
        log.warning("flight folder: %s was written but not listed (crash): listed again", folder.name)
    flight["submaps"].sort(key=lambda e: e["id"])
    first = max((e["id"] for e in flight["submaps"]), default=-1) + 1
    reset_offset = 0
    if resumed:
        reset_offset = last_reset_counter(flight_dir) + 1
        log.warning("flight folder %s: resuming flight %s with submap %d (new odometry origin, reset_counter from %d)",
                    flight_dir, flight["flight_id"], first, reset_offset)
    flight["segments"].append({"first_submap": first, "started_utc": _utc_now(),
                               "origin": "resume" if resumed else "start", "reset_offset": reset_offset})
    flight["complete"] = False
    write_flight(flight_dir, flight)
    return FlightStart(flight["flight_id"], resumed, first, reset_offset, tuple(recovered))


def _entry_of(folder: Path, manifest: dict) -> dict:
    data = (folder / "manifest.json").read_bytes()
    files = manifest["files"]
    return {"id": manifest["submap_id"], "folder": folder.name, "manifest_sha256": sha256(data),
            "keyframes": manifest["counts"]["keyframes"], "gaussians": manifest["counts"]["gaussians"],
            "images": manifest["counts"]["images"], "bytes": len(data) + sum(f["bytes"] for f in files.values()),
            "on_disk": True}


def last_reset_counter(flight_dir: str | Path) -> int:
    """The last ``reset_counter`` the estimator noted in ``resets.json`` (0 when none)."""
    try:
        value = parse_json((Path(flight_dir) / RESETS_FILE).read_bytes(), RESETS_FILE).get("reset_counter", 0)
    except (OSError, FlightFormatError):
        return 0
    return value if isinstance(value, int) and 0 <= value < 1 << 31 else 0


def note_reset_counter(flight_dir: str | Path, reset_counter: int) -> None:
    replace_file(Path(flight_dir) / RESETS_FILE, json.dumps({"reset_counter": int(reset_counter)}).encode())


def read_acknowledged(flight_dir: str | Path) -> set[int]:
    """The submap ids the ground acknowledged (``uploaded.json``; empty when there is none or it is unreadable)."""
    try:
        ids = read_json(Path(flight_dir) / UPLOADED_FILE).get("acknowledged", [])
    except FlightFormatError:
        return set()
    return {i for i in ids if isinstance(i, int)} if isinstance(ids, list) else set()


def write_acknowledged(flight_dir: str | Path, ids: set[int]) -> None:
    replace_file(Path(flight_dir) / UPLOADED_FILE, json.dumps({"acknowledged": sorted(ids)}).encode())


class SubmapStore:
    """Writes closed submaps into a flight folder opened by :func:`open_flight`, within the disk budget."""

    def __init__(self, flight_dir: str | Path, cfg: StoreConfig) -> None:
        self.flight_dir = Path(flight_dir)
        self.cfg = cfg
        self.flight = read_flight(self.flight_dir)
        self.counts = {"written": 0, "removed_acknowledged": 0, "written_without_images": 0, "not_written": 0,
                       "write_errors": 0}
        self.last_write_s = 0.0

    @property
    def next_submap_id(self) -> int:
        return max((e["id"] for e in self.flight["submaps"]), default=-1) + 1

    def bytes_on_disk(self) -> int:
        return sum(e["bytes"] for e in self.flight["submaps"] if e.get("on_disk", True))

    def write(self, submap: Submap) -> bool:
        """Write a closed submap (within the budget, see the module docstring); False when it could not be. Never
        raises for a full or failing disk: the flight goes on."""
        t = time.perf_counter()
        try:
            files = submap_files(submap, with_images=True)
            need = sum(len(d) for d in files.values()) + 4096
            budget = int(self.cfg.max_disk_mb * 2 ** 20)
            if self.bytes_on_disk() + need > budget:
                self._remove_acknowledged(need, budget)
            if self.bytes_on_disk() + need > budget and submap.images:
                files = {n: d for n, d in files.items() if not n.startswith("images/")}
                need = sum(len(d) for d in files.values()) + 4096
                self.counts["written_without_images"] += 1
                log.warning("flight folder: disk budget %.0f MB reached: submap %d written without its keyframe "
                            "images", self.cfg.max_disk_mb, submap.submap_id)
            if self.bytes_on_disk() + need > budget:
                self.counts["not_written"] += 1
                log.error("flight folder: disk budget %.0f MB reached and nothing acknowledged to remove: submap %d "
                          "not written", self.cfg.max_disk_mb, submap.submap_id)
                return False
            entry = write_submap(self.flight_dir, submap, files)
            self.flight["submaps"].append(entry)
            write_flight(self.flight_dir, self.flight)
        except OSError as e:
            self.counts["write_errors"] += 1
            log.error("flight folder: submap %d not written: %s", submap.submap_id, e)
            return False
        self.counts["written"] += 1
        self.last_write_s = time.perf_counter() - t
        log.info("flight folder: submap %d written (%d keyframes, %d Gaussians, %.1f MB, %.2f s)", submap.submap_id,
                 len(submap.keyframes), len(submap.gaussians), entry["bytes"] / 1e6, self.last_write_s)
        return True

    def _remove_acknowledged(self, need: int, budget: int) -> None:
        acknowledged = read_acknowledged(self.flight_dir)
        for entry in self.flight["submaps"]:  # oldest first
            if self.bytes_on_disk() + need <= budget:
                return
            if not entry.get("on_disk", True) or entry["id"] not in acknowledged:
                continue
            entry["on_disk"] = False
            write_flight(self.flight_dir, self.flight)  # listed as gone before it goes: a crash leaves no dangling entry
            shutil.rmtree(self.flight_dir / entry["folder"], ignore_errors=True)
            self.counts["removed_acknowledged"] += 1
            log.warning("flight folder: disk budget: removed submap %d (on the ground already)", entry["id"])

    def finish(self) -> None:
        """Mark the flight complete (all its submaps written)."""
        self.flight["complete"] = True
        write_flight(self.flight_dir, self.flight)

    def status(self) -> dict:
        return {"flight_dir": str(self.flight_dir), "submaps": len(self.flight["submaps"]),
                "disk_mb": round(self.bytes_on_disk() / 2 ** 20, 2), **self.counts,
                "last_write_ms": round(self.last_write_s * 1e3, 1)}

