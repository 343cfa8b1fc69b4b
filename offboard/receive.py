"""``lsg offboard receive``: fetch a flight's closed submaps from the drone over Zenoh into a flight folder.

The drone's side is ``onboard.runtime.upload``. Each round: ``flight.json`` is asked for; every submap it lists that is
not here yet is fetched file by file in chunks into ``OUT/.incoming/<submap>/`` (a file's partial bytes stay there, so
that a dropped link or a restarted receiver goes on from where it stopped), each file checked against its manifest's
sha256 and size, the whole submap validated (``read_submap``), then renamed into place; the drone is told
(``store/ack``) which submaps the ground holds. ``flight.json`` is written once every submap it lists is here (the
same bytes as the drone's). Ends when the drone's flight is complete and every submap is here, or on Ctrl-C.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from pathlib import Path
from typing import Callable, Optional

from onboard.io.atomic import publish_dir, replace_file, write_synced
from onboard.runtime.upload import store_keys
from onboard.submap.format import (FLIGHT_FILE, MANIFEST, FlightFormatError, check_flight, parse_json, read_submap,
                                   sha256)

log = logging.getLogger(__name__)


class LinkDown(Exception):
    """The drone did not answer (no route, timeout or an error reply)."""


class FlightReceiver:
    """Pulls one vehicle's flight into ``out_dir`` over an open Zenoh session."""

    def __init__(self, session, prefix: str, out_dir: str | Path, chunk_kb: int = 256, timeout_s: float = 5.0,
                 progress: Optional[Callable[[str], None]] = None) -> None:
        self.session = session
        self.keys = store_keys(prefix)
        self.out = Path(out_dir)
        self.chunk = chunk_kb << 10
        self.timeout_s = timeout_s
        self.progress = progress or (lambda message: None)
        self.bytes_received = 0
        self.flight: Optional[dict] = None

    # -- one round --------------------------------------------------------------------------------
    def sync(self) -> bool:
        """Fetch what is missing; True when the drone's flight is complete and all of it is here. LinkDown when the
        drone does not answer (what was fetched so far is kept)."""
        self.out.mkdir(parents=True, exist_ok=True)
        data = self._get(self.keys["flight"], "")
        flight = check_flight(parse_json(data, f"{FLIGHT_FILE} from the drone"), f"{FLIGHT_FILE} from the drone")
        self._check_same_flight(flight)
        self.flight = flight
        missing_on_drone = []
        for entry in flight["submaps"]:
            if self._have(entry):
                continue
            if not entry.get("on_disk", True):
                missing_on_drone.append(entry["id"])
                continue
            self._fetch_submap(entry)
        held = [e["id"] for e in flight["submaps"] if self._have(e)]
        self.session.put(self.keys["ack"], json.dumps({"flight_id": flight["flight_id"], "submaps": held}).encode())
        if len(held) == len(flight["submaps"]):
            replace_file(self.out / FLIGHT_FILE, data)
        elif missing_on_drone:
            log.warning("receive: submaps %s were removed on the drone before they got here", missing_on_drone)
        return bool(flight.get("complete")) and len(held) == len(flight["submaps"])

    def _check_same_flight(self, flight: dict) -> None:
        here = self.out / FLIGHT_FILE
        if here.exists():
            mine = parse_json(here.read_bytes(), here).get("flight_id")
            if mine != flight["flight_id"]:
                raise FlightFormatError(here, f"holds flight {mine}, the drone flies {flight['flight_id']}: receive "
                                              f"into another folder")

    def _have(self, entry: dict) -> bool:
        manifest = self.out / entry["folder"] / MANIFEST
        return manifest.is_file() and sha256(manifest.read_bytes()) == entry["manifest_sha256"]

    def _fetch_submap(self, entry: dict) -> None:
        folder = entry["folder"]
        staging = self.out / ".incoming" / folder
        (staging / "images").mkdir(parents=True, exist_ok=True)
        manifest_bytes = self._fetch_file(f"{folder}/{MANIFEST}", staging / MANIFEST, None, None)
        if sha256(manifest_bytes) != entry["manifest_sha256"]:
            (staging / MANIFEST).unlink()
            raise LinkDown(f"{folder}/{MANIFEST}: sha256 differs from flight.json (changed while fetched?)")
        manifest = parse_json(manifest_bytes, staging / MANIFEST)
        files = manifest.get("files", {})
        for i, (name, info) in enumerate(sorted(files.items())):
            self._fetch_file(f"{folder}/{name}", staging / name, info["bytes"], info["sha256"])
            self.progress(f"{folder}: {i + 1}/{len(files)} files")
        read_submap(staging, with_images=False)  # every checksum, count and shape, before it is put in place
        final = self.out / folder
        if final.exists():  # a copy that does not match flight.json: replaced
            shutil.rmtree(final)
        publish_dir(staging, final)
        self.progress(f"{folder}: received ({entry.get('bytes', 0) / 1e6:.1f} MB)")

    def _fetch_file(self, name: str, dest: Path, size: Optional[int], digest: Optional[str]) -> bytes:
        """The file ``name`` into ``dest``, resumed from ``dest.part``; checked when size and digest are given."""
        if dest.is_file() and (digest is None or sha256(dest.read_bytes()) == digest):
            return dest.read_bytes()
        part = dest.with_name(dest.name + ".part")
        if part.is_file() and (size is None or part.stat().st_size > size):  # unknown size: from the start
            part.unlink()
        have = part.stat().st_size if part.is_file() else 0
        with open(part, "ab") as f:
            while size is None or have < size:  # unknown size: until an empty chunk
                chunk = self._get(self.keys["file"], f"path={name};offset={have};length={self.chunk}")
                if not chunk:
                    break
                f.write(chunk)
                f.flush()
                have += len(chunk)
                self.bytes_received += len(chunk)
        data = part.read_bytes()
        if digest is not None and (len(data) != size or sha256(data) != digest):
            part.unlink()
            raise LinkDown(f"{name}: received {len(data)} bytes that do not match the manifest; fetched again")
        write_synced(part, data)
        part.replace(dest)
        return data

    def _get(self, key: str, parameters: str) -> bytes:
        selector = f"{key}?{parameters}" if parameters else key
        try:
            replies = list(self.session.get(selector, timeout=self.timeout_s))
        except Exception as e:
            raise LinkDown(f"{selector}: {e}") from None
        for reply in replies:
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            raise LinkDown(f"{selector}: the drone refused: {reply.err.payload.to_bytes().decode(errors='replace')}")
        raise LinkDown(f"{selector}: no answer within {self.timeout_s:g} s")

    # -- until done -------------------------------------------------------------------------------
    def run(self, until_complete: bool = True, retry_s: float = 2.0, give_up_s: Optional[float] = None) -> bool:
        """Sync rounds until the flight is complete and here (``until_complete``) or forever; a dropped link is
        retried every ``retry_s``. give_up_s: return False after this long without an answer."""
        last_answer = time.monotonic()
        announced_down = False
        while True:
            try:
                done = self.sync()
                last_answer = time.monotonic()
                if announced_down:
                    self.progress("link up again")
                    announced_down = False
                if done and until_complete:
                    return True
            except LinkDown as e:
                if not announced_down:
                    self.progress(f"link down ({e}); retrying every {retry_s:g} s")
                    announced_down = True
                if give_up_s is not None and time.monotonic() - last_answer > give_up_s:
                    return False
            time.sleep(retry_s)
