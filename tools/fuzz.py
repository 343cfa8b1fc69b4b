"""Fuzzing the parsers of outside input with seeded mutations of valid inputs: every case must read or raise the
parser's documented error, naming the file; never another exception.

Parsers covered so far: the flight folder (``onboard.submap.format``: ``flight.json``, ``manifest.json``,
``gaussians.ply``, ``keyframes.npz``, keyframe images). Mutations: bit flips, truncation, inserted bytes, an
emptied file, random JSON values (huge, negative, NaN, nested, path-like) in the JSON files, a folder where a file
should be.

    python -m tools.fuzz [--cases 10000] [--seed 0]
"""
from __future__ import annotations

import argparse
import collections
import json
import random
import shutil
import tempfile
import time
from pathlib import Path

from onboard.submap.format import FlightFormatError, read_flight, read_submap, validate_flight

WEIRD = [None, True, -1, 0, 2 ** 70, 1e308, float("nan"), "", "x" * 300, [], {}, [[[[]]]], "../../etc", {"a": 1}]


def mutate_bytes(data: bytes, rng: random.Random) -> bytes:
    kind = rng.randrange(4)
    if kind == 0 and data:  # bit flips
        b = bytearray(data)
        for _ in range(rng.randint(1, 8)):
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        return bytes(b)
    if kind == 1:  # truncation
        return data[:rng.randrange(len(data) + 1)]
    if kind == 2:  # inserted garbage
        at = rng.randrange(len(data) + 1)
        return data[:at] + bytes(rng.randrange(256) for _ in range(rng.randint(1, 64))) + data[at:]
    return b""


def mutate_json(data: bytes, rng: random.Random) -> bytes:
    """One value somewhere in the document replaced by one of :data:`WEIRD`."""
    d = json.loads(data)

    def walk(node, depth=0):
        if isinstance(node, (dict, list)) and node:
            key = rng.choice(list(node)) if isinstance(node, dict) else rng.randrange(len(node))
            if depth > 2 or rng.random() < 0.4:
                node[key] = rng.choice(WEIRD)
            else:
                walk(node[key], depth + 1)

    walk(d)
    return json.dumps(d, allow_nan=True).encode()


def flight_folder_case(pristine: Path, work: Path, seed: int) -> str:
    """Copy ``pristine`` (a valid flight folder) to ``work``, mutate one file, read it all. Returns 'read' or
    'rejected'; raises AssertionError when the error does not name the folder, and lets any other exception out."""
    rng = random.Random(seed)
    shutil.copytree(pristine, work)
    files = sorted(p for p in work.rglob("*") if p.is_file() and not p.name.startswith("."))
    target = rng.choice(files)
    if rng.random() < 0.05:
        target.unlink()
        target.mkdir()  # a folder where a file should be
    elif target.suffix == ".json" and rng.random() < 0.6:
        target.write_bytes(mutate_json(target.read_bytes(), rng))
    else:
        target.write_bytes(mutate_bytes(target.read_bytes(), rng))
    try:
        read_flight(work)
        validate_flight(work, with_images=True)
        for folder in sorted(work.glob("submap_*")):
            read_submap(folder, with_images=True)
    except FlightFormatError as e:
        assert str(work) in str(e), f"the error names no file of the folder: {e}"
        return "rejected"
    return "read"


def make_pristine(root: Path) -> Path:
    """A small valid flight folder with one submap (two keyframes, 50 Gaussians, images)."""
    import numpy as np

    from onboard.config import load_config
    from onboard.geometry.se3 import make_pose
    from onboard.splat import GaussianMap
    from onboard.submap.format import Submap, encode_image
    from onboard.submap.keyframes import KeyframeDatabase, KeyframeEntry
    from onboard.submap.store import SubmapStore, open_flight

    cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / "sim_indoor.yaml")
    open_flight(root, cfg)
    rng = np.random.default_rng(0)
    entries = [KeyframeEntry(k, k * 50_000_000, make_pose(np.eye(3), [k, 0, 0]), np.eye(4), np.eye(4), 1.0, True,
                             rng.uniform(0, 16, (5, 2)).astype(np.float32), rng.normal(size=(5, 128)).astype(np.float16),
                             rng.uniform(1, 3, (5, 3)).astype(np.float32)) for k in (0, 1)]
    g = GaussianMap.create(rng.normal(size=(50, 3)), np.full(50, 0.05), rng.uniform(0, 1, (50, 3)), np.full(50, 0.5),
                           keyframe_ids=rng.choice([0, 1], 50), isotropic=True)
    images = {k: encode_image(rng.integers(0, 255, (12, 16, 3), dtype=np.uint8)) for k in (0, 1)}
    SubmapStore(root, cfg.store).write(Submap(0, g, KeyframeDatabase.from_entries(entries), images, 1.0))
    return root


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", type=int, default=10000)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="lsg-fuzz-") as tmp:
        pristine = make_pristine(Path(tmp) / "pristine")
        counts, other = collections.Counter(), collections.Counter()
        t0 = time.perf_counter()
        for i in range(a.cases):
            work = Path(tmp) / f"case_{i}"
            try:
                counts[flight_folder_case(pristine, work, a.seed + i)] += 1
            except Exception as e:  # what the parsers must never do: counted and shown
                other[f"{type(e).__name__}: {str(e)[:100]}"] += 1
            shutil.rmtree(work, ignore_errors=True)
        seconds = time.perf_counter() - t0
    print("| parser | cases | read | rejected (FlightFormatError naming the file) | anything else | s |")
    print("|---|---|---|---|---|---|")
    print(f"| flight folder | {a.cases} | {counts['read']} | {counts['rejected']} | {sum(other.values())} | "
          f"{seconds:.0f} |")
    for what, n in other.most_common(10):
        print(f"  {n} x {what}")


if __name__ == "__main__":
    main()
