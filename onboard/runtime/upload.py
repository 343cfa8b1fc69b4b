"""Closed submaps to the ground over Zenoh, from the flight folder, without delaying the frame path.

Keys under the vehicle prefix (:func:`store_keys`):

- ``<prefix>/store/announce``: a JSON message per closed submap as it appears in ``flight.json`` (flight id, submap
  id, folder, manifest sha256, bytes);
- ``<prefix>/store/flight`` (queryable): the bytes of ``flight.json``;
- ``<prefix>/store/file?path=submap_0003/gaussians.ply;offset=0;length=262144`` (queryable): a chunk of a file the
  flight lists (a listed submap's ``manifest.json`` or a file its manifest names; anything else is refused);
- ``<prefix>/store/ack``: the ground's JSON ``{"flight_id": ..., "submaps": [ids]}`` once it has verified them;
  kept in ``uploaded.json``, which the store's disk budget reads.

Queries wait in Zenoh's channel and are answered by one thread of lower priority (nice +10), paced to
``store.upload_max_mbps``: Zenoh's receiving thread (which takes the frames) only queues them.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import threading
import time
from pathlib import Path
from typing import Optional

from ..config import StoreConfig
from ..submap.format import FLIGHT_FILE, MANIFEST, FlightFormatError, parse_json, read_flight, read_manifest
from ..submap.store import read_acknowledged, write_acknowledged

log = logging.getLogger(__name__)


def store_keys(prefix: str) -> dict[str, str]:
    return {name: f"{prefix}/store/{name}" for name in ("announce", "flight", "file", "ack")}


class SubmapUploader:
    """Serves one flight folder's closed submaps on a Zenoh session; see the module docstring."""

    def __init__(self, session, prefix: str, flight_dir: str | Path, cfg: StoreConfig, poll_s: float = 0.5) -> None:
        self.flight_dir = Path(flight_dir)
        self.cfg = cfg
        self.poll_s = poll_s
        self.keys = store_keys(prefix)
        self.counts = {"announced": 0, "queries": 0, "bytes_sent": 0, "refused": 0, "acknowledged": 0}
        self._acknowledged = read_acknowledged(self.flight_dir)
        self.counts["acknowledged"] = len(self._acknowledged)
        self._announced: set[int] = set()
        self._flight: Optional[dict] = None
        self._flight_stamp = None
        self._manifests: dict[str, set[str]] = {}
        self._acks: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._announce = session.declare_publisher(self.keys["announce"])
        self._flight_queries = session.declare_queryable(self.keys["flight"])
        self._file_queries = session.declare_queryable(self.keys["file"])
        self._ack_sub = session.declare_subscriber(self.keys["ack"], lambda s: self._acks.put(s.payload.to_bytes()))
        self._next_send = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="onboard-upload", daemon=True)
        self._thread.start()

    # -- the upload thread ---------------------------------------------------------------------
    def _run(self) -> None:
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)  # this thread only (Linux)
        except (OSError, AttributeError):
            pass
        last_poll = 0.0
        while not self._stop.is_set():
            if time.monotonic() - last_poll >= self.poll_s:
                last_poll = time.monotonic()
                self._refresh()
            busy = self._serve(self._flight_queries, self._answer_flight)
            busy |= self._serve(self._file_queries, self._answer_file)
            busy |= self._take_acks()
            if not busy:
                self._stop.wait(0.02)

    def _refresh(self) -> None:
        """Reread ``flight.json`` when it changed; announce the submaps not announced yet."""
        try:
            st = (self.flight_dir / FLIGHT_FILE).stat()
            stamp = (st.st_mtime_ns, st.st_size, st.st_ino)
            if stamp == self._flight_stamp:
                return
            flight = read_flight(self.flight_dir)
        except (OSError, FlightFormatError) as e:
            log.warning("upload: cannot read the flight file: %s", e)
            return
        self._flight, self._flight_stamp = flight, stamp
        for entry in flight["submaps"]:
            if entry["id"] in self._announced or not entry.get("on_disk", True):
                continue
            self._announce.put(json.dumps({"flight_id": flight["flight_id"], **entry}).encode())
            self._announced.add(entry["id"])
            self.counts["announced"] += 1

    def _serve(self, queryable, answer) -> bool:
        try:
            query = queryable.try_recv()
        except Exception:  # undeclared on close
            return False
        if query is None:
            return False
        self.counts["queries"] += 1
        try:
            answer(query)
        except Exception as e:  # one bad query never stops the upload
            self.counts["refused"] += 1
            try:
                query.reply_err(f"{type(e).__name__}: {e}".encode())
            except Exception:
                pass
        finally:
            query.drop()
        return True

    def _answer_flight(self, query) -> None:
        data = (self.flight_dir / FLIGHT_FILE).read_bytes()
        self._pace(len(data))
        query.reply(self.keys["flight"], data)

    def _answer_file(self, query) -> None:
        params = query.parameters
        name = params.get("path") or ""
        try:
            offset, length = int(params.get("offset") or 0), int(params.get("length") or 0)
        except ValueError:
            raise ValueError("offset and length must be integers") from None
        length = min(length or self.cfg.upload_chunk_kb << 10, self.cfg.upload_chunk_kb << 10)
        if offset < 0 or length <= 0:
            raise ValueError("offset must be >= 0 and length > 0")
        path = self._servable(name)
        with open(path, "rb") as f:
            f.seek(offset)
            data = f.read(length)
        self._pace(len(data))
        query.reply(self.keys["file"], data)
        self.counts["bytes_sent"] += len(data)

    def _servable(self, name: str) -> Path:
        """The file ``name`` ('submap_NNNN/<file>') if the flight lists it; ValueError otherwise."""
        folder, _, inner = name.partition("/")
        listed = {e["folder"] for e in (self._flight or {}).get("submaps", []) if e.get("on_disk", True)}
        if folder not in listed:
            raise ValueError(f"{name[:80]!r} is not in a listed submap")
        if folder not in self._manifests:
            self._manifests[folder] = {MANIFEST, *read_manifest(self.flight_dir / folder)["files"]}
        if inner not in self._manifests[folder]:
            raise ValueError(f"{name[:80]!r} is not a file of its submap")
        return self.flight_dir / folder / inner

    def _pace(self, n: int) -> None:
        """Sleep so that the bytes sent stay under ``store.upload_max_mbps``."""
        if self.cfg.upload_max_mbps <= 0:
            return
        now = time.monotonic()
        wait = self._next_send - now
        if wait > 0:
            self._stop.wait(wait)
        self._next_send = max(now, self._next_send) + n * 8 / (self.cfg.upload_max_mbps * 1e6)

    def _take_acks(self) -> bool:
        changed = False
        while True:
            try:
                data = self._acks.get_nowait()
            except queue.Empty:
                break
            try:
                ack = parse_json(data, "ack")
            except FlightFormatError:
                self.counts["refused"] += 1
                continue
            flight_id = (self._flight or {}).get("flight_id")
            ids = ack.get("submaps")
            if ack.get("flight_id") != flight_id or not isinstance(ids, list):
                continue
            new = {i for i in ids if isinstance(i, int) and not isinstance(i, bool)} - self._acknowledged
            if new:
                self._acknowledged |= new
                changed = True
        if changed:
            try:
                write_acknowledged(self.flight_dir, self._acknowledged)
            except OSError as e:
                log.warning("upload: cannot write %s: %s", self.flight_dir / "uploaded.json", e)
            self.counts["acknowledged"] = len(self._acknowledged)
            log.info("upload: the ground has %d submaps", len(self._acknowledged))
        return changed

    def _all_acknowledged(self) -> bool:
        try:
            flight = read_flight(self.flight_dir)
        except FlightFormatError:
            return True
        return {e["id"] for e in flight["submaps"] if e.get("on_disk", True)} <= self._acknowledged

    # -- outside ---------------------------------------------------------------------------------
    def status(self) -> dict:
        return dict(self.counts)

    def close(self, linger_s: float = 0.0) -> None:
        """Stop serving. linger_s: when the ground has asked for something in this run, first wait up to this long
        for it to acknowledge every submap on disk (the last one is written as the flight ends)."""
        t0 = time.monotonic()
        while linger_s > 0 and self.counts["queries"] and time.monotonic() - t0 < linger_s and not self._all_acknowledged():
            time.sleep(0.1)
        self._stop.set()
        self._thread.join(5)
        for entity in (self._flight_queries, self._file_queries, self._ack_sub, self._announce):
            try:
                entity.undeclare()
            except Exception:
                pass
