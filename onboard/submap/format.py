"""The flight folder: the one interface between the drone and the ground.

::

    FLIGHT_DIR/
      flight.json              flight id, rig and calibration, config, format version, segments, the ordered submaps
      submap_0000/
        gaussians.ply          the submap's Gaussians, original 3DGS layout (+ keyframe_id per Gaussian)
        keyframes.npz          the keyframe database (onboard.submap.keyframes), read with allow_pickle=False
        images/kf_<id>.png     each mapping keyframe's left image (optional; .jpg when configured)
        manifest.json          format version, counts, anchor pose, time span, length, sha256 and size of every file
      submap_0001/ ...

A submap folder is filled under ``.submap_NNNN.staging``, every file synced, then renamed into place; ``flight.json``
is replaced atomically after it. Reading validates the version, every checksum and size, the counts against the
manifest, shapes and finiteness, and names the file and the problem on any failure (:class:`FlightFormatError`).
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import cv2
import numpy as np

from ..errors import InputError
from ..io.atomic import publish_dir, replace_file, write_synced
from ..splat.gaussians import GaussianMap
from ..splat.ply import PlyError, parse_ply, ply_bytes
from .keyframes import KeyframeDatabase, KeyframeDatabaseError

FORMAT_VERSION = 1
FLIGHT_FILE = "flight.json"
MANIFEST = "manifest.json"
MAX_JSON_BYTES = 64 << 20
PNG_MAGIC, JPEG_MAGIC = b"\x89PNG", b"\xff\xd8"
IMAGE_MAGIC = (PNG_MAGIC, JPEG_MAGIC)


class FlightFormatError(InputError):
    """A flight folder, submap or file that is not valid; the message names the file."""

    def __init__(self, path: str | Path, message: str) -> None:
        self.path = str(path)
        super().__init__(f"{path}: {message}")


def submap_folder(submap_id: int) -> str:
    return f"submap_{submap_id:04d}"


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


@dataclass
class Submap:
    """A closed submap. images: keyframe id -> its left image as stored (PNG or JPEG bytes; empty: not kept);
    length_m: the trajectory length inside it; submap_id: its place in the flight."""

    submap_id: int
    gaussians: GaussianMap
    keyframes: KeyframeDatabase
    images: dict[int, bytes] = field(default_factory=dict)
    length_m: float = 0.0

    @property
    def anchor(self) -> np.ndarray:
        """(4, 4) the first keyframe's pose, T_world_cam (identity when there is none)."""
        return self.keyframes.T_world_cam[0] if len(self.keyframes) else np.eye(4)


def encode_image(image: np.ndarray, image_format: str = "png", jpeg_quality: int = 90) -> bytes:
    """An RGB or gray uint8 image (H, W[, 3]) as PNG or JPEG bytes."""
    bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if image_format == "jpg" else []
    ok, data = cv2.imencode(f".{image_format}", bgr, params)
    if not ok:
        raise ValueError(f"cannot encode a {image.shape} image as {image_format}")
    return data.tobytes()


def decode_image(data: bytes) -> Optional[np.ndarray]:
    """Inverse of :func:`encode_image` (RGB or gray uint8); None when the bytes are not a PNG or JPEG image."""
    if not data.startswith(IMAGE_MAGIC):
        return None
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None or image.dtype != np.uint8:
        return None
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB) if image.ndim == 3 else image


def image_name(keyframe_id: int, data: bytes) -> str:
    extension = "png" if data.startswith(PNG_MAGIC) else "jpg"
    return f"images/kf_{keyframe_id:06d}.{extension}"


def submap_files(submap: Submap, with_images: bool = True) -> dict[str, bytes]:
    """The submap's files (name inside its folder -> bytes), the manifest excluded."""
    files = {"gaussians.ply": ply_bytes(submap.gaussians), "keyframes.npz": submap.keyframes.to_bytes()}
    if with_images:
        files.update({image_name(k, data): data for k, data in sorted(submap.images.items())})
    return files


def manifest_of(submap: Submap, files: dict[str, bytes]) -> dict:
    db = submap.keyframes
    return {"format": "lsg-submap", "version": FORMAT_VERSION, "submap_id": submap.submap_id,
            "counts": {"gaussians": len(submap.gaussians), "keyframes": len(db),
                       "keypoints": int(db.offsets[-1]), "images": sum(n.startswith("images/") for n in files)},
            "anchor_T_world_cam": submap.anchor.tolist(),
            "time_span_ns": [int(db.stamps_ns.min()), int(db.stamps_ns.max())] if len(db) else [0, 0],
            "keyframe_ids": db.ids.tolist(), "length_m": float(submap.length_m),
            "files": {name: {"sha256": sha256(data), "bytes": len(data)} for name, data in sorted(files.items())}}


def write_submap(flight_dir: str | Path, submap: Submap, files: Optional[dict[str, bytes]] = None) -> dict:
    """Write ``submap`` (with ``files`` from :func:`submap_files`, made here when not given) into ``flight_dir``
    atomically; returns its entry for ``flight.json``. A folder of the same id already there is an error."""
    flight_dir = Path(flight_dir)
    files = submap_files(submap) if files is None else files
    folder = submap_folder(submap.submap_id)
    final = flight_dir / folder
    if final.exists():
        raise FileExistsError(f"{final}: a submap of this id is in the flight already")
    staging = flight_dir / f".{folder}.staging"
    shutil.rmtree(staging, ignore_errors=True)
    (staging / "images").mkdir(parents=True)
    for name, data in files.items():
        write_synced(staging / name, data)
    manifest = json.dumps(manifest_of(submap, files), indent=1).encode()
    write_synced(staging / MANIFEST, manifest)
    publish_dir(staging, final)
    return {"id": submap.submap_id, "folder": folder, "manifest_sha256": sha256(manifest),
            "keyframes": len(submap.keyframes), "gaussians": len(submap.gaussians),
            "images": sum(n.startswith("images/") for n in files),
            "bytes": len(manifest) + sum(len(d) for d in files.values()), "on_disk": True}


# -- reading ---------------------------------------------------------------------------------------
def read_json(path: Path) -> dict:
    """A JSON object from ``path``; FlightFormatError naming it when missing, too large, not JSON or not an object."""
    try:
        if path.stat().st_size > MAX_JSON_BYTES:
            raise FlightFormatError(path, f"larger than {MAX_JSON_BYTES >> 20} MiB")
        return parse_json(path.read_bytes(), path)
    except FileNotFoundError:
        raise FlightFormatError(path, "missing") from None
    except (IsADirectoryError, NotADirectoryError, PermissionError) as e:
        raise FlightFormatError(path, f"cannot read: {e.strerror}") from None


def parse_json(data: bytes, path: str | Path) -> dict:
    try:
        value = json.loads(data)
    except (ValueError, RecursionError) as e:  # JSONDecodeError, UnicodeDecodeError, 5000-digit integers, deep nests
        raise FlightFormatError(path, f"not valid JSON ({type(e).__name__}: {str(e)[:120]})") from None
    if not isinstance(value, dict):
        raise FlightFormatError(path, f"holds a {type(value).__name__}, expected a JSON object")
    return value


def _get(d: dict, key: str, kind, path: Path) -> Any:
    value = d.get(key)
    if not isinstance(value, kind) or isinstance(value, bool) and kind is not bool:
        raise FlightFormatError(path, f"'{key}' is {type(value).__name__}, expected {getattr(kind, '__name__', kind)}")
    return value


def _check_version(d: dict, kind: str, path: Path) -> None:
    if d.get("format") != kind:
        raise FlightFormatError(path, f"not an {kind} file (format {str(d.get('format'))[:40]!r})")
    version = d.get("version")
    if version != FORMAT_VERSION:
        raise FlightFormatError(path, f"unknown format version {str(version)[:20]} (this reader knows "
                                      f"{FORMAT_VERSION})")


def read_manifest(folder: str | Path) -> dict:
    """The submap's ``manifest.json``, its version and the shape of its entries checked."""
    path = Path(folder) / MANIFEST
    m = read_json(path)
    _check_version(m, "lsg-submap", path)
    _get(m, "submap_id", int, path)
    counts = _get(m, "counts", dict, path)
    for key in ("gaussians", "keyframes", "keypoints", "images"):
        if not isinstance(counts.get(key), int) or counts[key] < 0:
            raise FlightFormatError(path, f"counts.{key} is not a count")
    files = _get(m, "files", dict, path)
    for name, entry in files.items():
        parts = Path(name).parts
        if not name or Path(name).is_absolute() or ".." in parts or len(parts) > 2 or \
                not isinstance(entry, dict) or not isinstance(entry.get("sha256"), str) or \
                not isinstance(entry.get("bytes"), int):
            raise FlightFormatError(path, f"bad file entry {name[:80]!r}")
    for name in ("gaussians.ply", "keyframes.npz"):
        if name not in files:
            raise FlightFormatError(path, f"lists no {name}")
    anchor = np.asarray(m.get("anchor_T_world_cam"), dtype=object)
    if anchor.shape != (4, 4):
        raise FlightFormatError(path, "anchor_T_world_cam is not a 4x4")
    return m


def read_submap_files(folder: str | Path, manifest: Optional[dict] = None) -> dict[str, bytes]:
    """Every file the manifest lists, each checked against its size and sha256."""
    folder = Path(folder)
    manifest = read_manifest(folder) if manifest is None else manifest
    out = {}
    for name, entry in manifest["files"].items():
        path = folder / name
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise FlightFormatError(path, "missing (listed in the manifest)") from None
        except OSError as e:
            raise FlightFormatError(path, f"cannot read: {e.strerror or e}") from None
        if len(data) != entry["bytes"]:
            raise FlightFormatError(path, f"{len(data)} bytes, the manifest says {entry['bytes']} (truncated?)")
        if sha256(data) != entry["sha256"]:
            raise FlightFormatError(path, "sha256 does not match the manifest (corrupt)")
        out[name] = data
    return out


def read_submap(folder: str | Path, with_images: bool = True) -> Submap:
    """Load and validate a closed submap folder; FlightFormatError naming the file on any problem. with_images
    False: the images' checksums are checked but they are not decoded."""
    folder = Path(folder)
    manifest = read_manifest(folder)
    files = read_submap_files(folder, manifest)
    counts = manifest["counts"]
    try:
        gaussians = parse_ply(files["gaussians.ply"], folder / "gaussians.ply")
    except PlyError as e:
        raise FlightFormatError(folder / "gaussians.ply", str(e).split(": ", 1)[-1]) from None
    if len(gaussians) != counts["gaussians"]:
        raise FlightFormatError(folder / "gaussians.ply", f"{len(gaussians)} Gaussians, the manifest says "
                                                          f"{counts['gaussians']}")
    try:
        db = KeyframeDatabase.from_bytes(files["keyframes.npz"])
    except KeyframeDatabaseError as e:
        raise FlightFormatError(folder / "keyframes.npz", str(e)) from None
    if len(db) != counts["keyframes"] or int(db.offsets[-1]) != counts["keypoints"]:
        raise FlightFormatError(folder / "keyframes.npz", f"{len(db)} keyframes / {int(db.offsets[-1])} keypoints, "
                                                          f"the manifest says {counts['keyframes']} / "
                                                          f"{counts['keypoints']}")
    unknown = set(np.unique(gaussians.keyframe_ids.numpy()).tolist()) - set(db.ids.tolist())
    if unknown:
        raise FlightFormatError(folder / "gaussians.ply", f"Gaussians of keyframes {sorted(unknown)[:5]} that the "
                                                          f"keyframe database does not hold")
    image_files = {n: d for n, d in files.items() if n.startswith("images/")}
    if len(image_files) != counts["images"]:
        raise FlightFormatError(folder / MANIFEST, f"lists {len(image_files)} images, counts say {counts['images']}")
    images = {}
    for name, data in image_files.items():
        stem = Path(name).stem
        if not stem.startswith("kf_") or not stem[3:].isdigit() or (decode_image(data) is None if with_images
                                                                    else not data.startswith(IMAGE_MAGIC)):
            raise FlightFormatError(folder / name, "not a keyframe image")
        images[int(stem[3:])] = data
    length = manifest.get("length_m", 0.0)
    return Submap(manifest["submap_id"], gaussians, db, images,
                  float(length) if isinstance(length, (int, float)) and math.isfinite(length) else 0.0)


# -- the flight file -------------------------------------------------------------------------------
def new_flight(flight_id: str, created_utc: str, rig: dict, config: dict) -> dict:
    return {"format": "lsg-flight", "version": FORMAT_VERSION, "flight_id": flight_id, "created_utc": created_utc,
            "rig": rig, "config": config, "segments": [], "submaps": [], "complete": False}


def read_flight(flight_dir: str | Path) -> dict:
    """``flight.json`` of ``flight_dir``, its version and submap list checked (the submaps themselves are not read:
    :func:`read_submap` each)."""
    path = Path(flight_dir) / FLIGHT_FILE
    return check_flight(read_json(path), path)


def check_flight(f: dict, path: str | Path) -> dict:
    path = Path(path)
    _check_version(f, "lsg-flight", path)
    _get(f, "flight_id", str, path)
    _get(f, "rig", dict, path)
    _get(f, "segments", list, path)
    seen = set()
    for entry in _get(f, "submaps", list, path):
        if not isinstance(entry, dict) or not isinstance(entry.get("id"), int) or \
                entry.get("folder") != submap_folder(entry["id"]) or not isinstance(entry.get("manifest_sha256"), str):
            raise FlightFormatError(path, f"bad submap entry {str(entry)[:80]}")
        if entry["id"] in seen:
            raise FlightFormatError(path, f"submap {entry['id']} listed twice")
        seen.add(entry["id"])
    return f


def write_flight(flight_dir: str | Path, flight: dict) -> None:
    """Replace ``flight.json`` atomically."""
    replace_file(Path(flight_dir) / FLIGHT_FILE, json.dumps(flight, indent=1).encode())


def validate_flight(flight_dir: str | Path, with_images: bool = False,
                    skipped: Optional[list[tuple[str, str]]] = None) -> list[Submap]:
    """Every submap on disk of the flight in ``flight_dir``, each validated (manifest checksum against
    ``flight.json`` too); FlightFormatError naming the file at the first problem. ``skipped`` given: a submap that
    fails is left out and (its folder, the error) appended there instead (``flight.json`` itself must be valid)."""
    flight_dir = Path(flight_dir)
    flight = check_flight(read_json(flight_dir / FLIGHT_FILE), flight_dir / FLIGHT_FILE)
    out = []
    for entry in flight["submaps"]:
        if not entry.get("on_disk", True):
            continue
        try:
            out.append(_validated_submap(flight_dir, entry, with_images))
        except FlightFormatError as e:
            if skipped is None:
                raise
            skipped.append((entry["folder"], str(e)))
    return out


def _validated_submap(flight_dir: Path, entry: dict, with_images: bool) -> Submap:
    manifest = flight_dir / entry["folder"] / "manifest.json"
    try:
        data = manifest.read_bytes()
    except OSError:
        raise FlightFormatError(manifest, "missing (the submap is listed in flight.json)") from None
    if sha256(data) != entry["manifest_sha256"]:
        raise FlightFormatError(manifest, "sha256 does not match flight.json")
    return read_submap(flight_dir / entry["folder"], with_images=with_images)
