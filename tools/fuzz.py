"""Fuzzing the parsers of outside input with seeded mutations of valid inputs written by the project's own writers:
every case must read or raise the parser's documented error (an :class:`onboard.errors.InputError`, naming the file
for the file readers); never another exception, nor a hang.

Parsers: the flight folder (``flight.json``, ``manifest.json``, ``gaussians.ply``, ``keyframes.npz``, images), the
Zenoh messages (stereo frame raw / PNG, pose, status), MCAP flight logs, KITTI and EuRoC folders, trajectory files
(TUM, KITTI, EuRoC csv), config files and overrides, 3DGS PLY. Mutations: bit flips, truncation, inserted bytes,
an emptied file; random values (huge, negative, NaN, infinite, nested, path-like, wrong type) in JSON, YAML and text
tokens; a folder where a file should be.

    python -m tools.fuzz [--cases 10000] [--seed 0] [--only NAME ...]
"""
from __future__ import annotations

import argparse
import collections
import json
import random
import re
import shutil
import signal
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from onboard.errors import InputError

REPO = Path(__file__).resolve().parents[1]
WEIRD = [None, True, -1, 0, 2 ** 70, -2 ** 63, 1e308, float("nan"), float("inf"), "", "x" * 300, [], {}, [[[[]]]],
         "../../etc", {"a": 1}, "\x00", "é"]
TEXT_WEIRD = ["nan", "inf", "-inf", "1e309", "-1", "0", "99999999999999999999999", "٣", "\x00", "abc", "", "1.5.5",
              "18446744073709551615", " ", "0x10"]
CASE_SECONDS = 20  # a case still running after this is a hang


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


def mutate_text(data: bytes, rng: random.Random) -> bytes:
    """One whitespace / comma separated token replaced by one of :data:`TEXT_WEIRD` (or a line duplicated, or
    two lines swapped: out-of-order stamps)."""
    text = data.decode("utf-8", "replace")
    tokens = re.split(r"([\s,]+)", text)
    kind = rng.randrange(3)
    lines = text.splitlines(keepends=True)
    if kind == 1 and len(lines) > 2:
        i = rng.randrange(1, len(lines) - 1)
        lines[i], lines[i + 1] = lines[i + 1], lines[i]
        return "".join(lines).encode()
    if kind == 2 and lines:
        i = rng.randrange(len(lines))
        return "".join(lines[:i + 1] + lines[i:]).encode()
    words = [i for i, t in enumerate(tokens) if t and not re.fullmatch(r"[\s,]+", t)]
    if words:
        tokens[rng.choice(words)] = rng.choice(TEXT_WEIRD)
    return "".join(tokens).encode("utf-8", "surrogatepass")


def mutate_file(target: Path, rng: random.Random, structured: Callable[[bytes, random.Random], bytes] | None) -> None:
    """Mutate one file in place: a folder for it (5 %), a structured mutation (60 % where one exists), else bytes."""
    if rng.random() < 0.05:
        target.unlink()
        target.mkdir()
        return
    data = target.read_bytes()
    if structured is not None and rng.random() < 0.6:
        try:
            target.write_bytes(structured(data, rng))
            return
        except (ValueError, UnicodeDecodeError):  # not parseable by the structured mutator: bytes instead
            pass
    target.write_bytes(mutate_bytes(data, rng))


@dataclass
class Target:
    """name; make(root) -> the pristine input (a folder, a file or bytes); case(pristine, work, rng) -> 'read' or
    'rejected' (raising anything else is a finding)."""

    name: str
    make: Callable[[Path], Any]
    case: Callable[[Any, Path, random.Random], str]


def _folder_case(read: Callable[[Path], None], structured_for: Callable[[Path], Any] = lambda p: None,
                 names_file: bool = True) -> Callable[[Path, Path, random.Random], str]:
    """A case on a folder input: copy it, mutate one file, ``read`` the copy."""

    def case(pristine: Path, work: Path, rng: random.Random) -> str:
        shutil.copytree(pristine, work)
        files = sorted(p for p in work.rglob("*") if p.is_file() and not p.name.startswith("."))
        target = rng.choice(files)
        mutate_file(target, rng, structured_for(target))
        try:
            read(work)
        except InputError as e:
            if names_file:
                assert str(work) in str(e), f"the error names no file of the input: {e}"
            return "rejected"
        return "read"

    return case


# -- the flight folder ---------------------------------------------------------------------------
def make_flight(root: Path) -> Path:
    """A small valid flight folder with one submap (two keyframes, 50 Gaussians, images)."""
    from onboard.config import load_config
    from onboard.geometry.se3 import make_pose
    from onboard.splat import GaussianMap
    from onboard.submap.format import Submap, encode_image
    from onboard.submap.keyframes import KeyframeDatabase, KeyframeEntry
    from onboard.submap.store import SubmapStore, open_flight

    cfg = load_config(REPO / "configs" / "sim_indoor.yaml")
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


def read_flight_folder(work: Path) -> None:
    from onboard.submap.format import read_flight, read_submap, validate_flight

    read_flight(work)
    validate_flight(work, with_images=True)
    for folder in sorted(work.glob("submap_*")):
        read_submap(folder, with_images=True)


# -- messages ------------------------------------------------------------------------------------
def make_messages(_root: Path) -> dict[str, bytes]:
    from onboard.runtime.messages import FrameMessage, PoseMessage, encode_frame, encode_pose, encode_status

    rng = np.random.default_rng(0)
    left, right = (rng.integers(0, 255, (12, 16), dtype=np.uint8) for _ in range(2))
    frame = FrameMessage(123_000_000, left, right)
    return {"frame_raw": encode_frame(frame, "raw"), "frame_png": encode_frame(frame, "png"),
            "pose": encode_pose(PoseMessage(123_000_000, np.eye(4), 0.9, 0)),
            "status": encode_status({"state": "ok", "frames": 3, "latency_ms": {"p50": 1.5}, "list": [1, 2]})}


def message_case(pristine: dict[str, bytes], _work: Path, rng: random.Random) -> str:
    from onboard.runtime.messages import MessageError, decode_frame, decode_pose, decode_status

    kind = rng.choice(sorted(pristine))
    data = pristine[kind]
    if kind == "status" and rng.random() < 0.6:
        data = mutate_json(data, rng) if rng.random() < 0.7 else b"[" * 5000 + b"]" * 5000
    else:
        data = mutate_bytes(data, rng)
    decode = {"frame_raw": decode_frame, "frame_png": decode_frame, "pose": decode_pose, "status": decode_status}[kind]
    try:
        decode(data)
    except MessageError:
        return "rejected"
    return "read"


# -- MCAP logs, KITTI and EuRoC folders -----------------------------------------------------------
def make_log(root: Path) -> Path:
    """A 3-frame simulated log at 32x24 (with ground truth and depth)."""
    from onboard.config import load_config
    from tools.sim.simulator import record_simulation

    cfg = load_config(REPO / "configs" / "sim_indoor.yaml",
                      ["rig.width=32", "rig.height=24", "rig.fx=19.0", "rig.fy=19.0", "rig.cx=15.5", "rig.cy=11.5",
                       "sim.trajectory.num_frames=3"])
    root.mkdir(parents=True)
    record_simulation(cfg, root / "flight.mcap")
    return root


def read_log_folder(work: Path) -> None:
    from onboard.io.mcap_log import McapLogReader, read_ground_truth

    path = work / "flight.mcap"
    for _ in McapLogReader(path):
        pass
    read_ground_truth(path)


def _converted(to: str) -> Callable[[Path], Path]:
    """A maker of the 3-frame log converted to a ``to`` folder (kitti or euroc)."""

    def make(root: Path) -> Path:
        from tools.convert import convert

        log = make_log(root / "log")
        convert(log / "flight.mcap", root / to, to)
        shutil.rmtree(log)
        return root / to

    return make


def read_kitti_folder(work: Path) -> None:
    from onboard.io.kitti import KittiReader

    for _ in KittiReader(work, "00"):
        pass


def read_euroc_folder(work: Path) -> None:
    from onboard.io.euroc import EurocReader

    for _ in EurocReader(work):
        pass


def _text_files(path: Path):
    return mutate_text if path.suffix in (".txt", ".csv", ".yaml", ".tum") else None


# -- trajectories --------------------------------------------------------------------------------
def make_trajectories(root: Path) -> Path:
    from onboard.geometry.se3 import make_pose, so3_exp
    from onboard.io.trajectory_files import write_euroc_groundtruth, write_kitti_poses, write_tum

    root.mkdir(parents=True)
    stamps = np.arange(6, dtype=np.int64) * 100_000_000 + 1_000_000_000
    poses = np.array([make_pose(so3_exp([0, 0.1 * i, 0]), [i, 0.5 * i, 0]) for i in range(6)])
    write_tum(root / "a.tum", stamps, poses)
    write_kitti_poses(root / "b.txt", poses)
    write_euroc_groundtruth(root / "c.csv", stamps, poses)
    return root


def read_trajectories(work: Path) -> None:
    from onboard.io.trajectory_files import load_trajectory

    for name in ("a.tum", "b.txt", "c.csv"):
        load_trajectory(work / name)


# -- config --------------------------------------------------------------------------------------
def make_config(root: Path) -> Path:
    """The indoor simulator config as one file (its ``extends`` chain merged)."""
    import yaml

    from onboard.config import _load_tree

    root.mkdir(parents=True)
    tree = _load_tree(REPO / "configs" / "sim_indoor.yaml")
    tree["sim"]["trajectory"]["path"] = str(REPO / "tools" / "sim" / "trajectories" / "V102_groundtruth_50hz.csv")
    (root / "config.yaml").write_text(yaml.safe_dump(tree))
    return root


def mutate_yaml(data: bytes, rng: random.Random) -> bytes:
    """One value of the document replaced (WEIRD, deep nesting, an alias bomb) or a key renamed."""
    import yaml

    tree = yaml.safe_load(data)
    kind = rng.randrange(4)
    if kind == 0:
        return data + b"\nbomb: &a [1, 1, 1, 1, 1, 1, 1, 1, 1]\n" + b"".join(
            f"b{i}: &a{i} [*{'a' if i == 0 else f'a{i - 1}'}, *{'a' if i == 0 else f'a{i - 1}'}]\n".encode()
            for i in range(30))
    if kind == 1:
        return data + b"\ndeep: " + b"[" * 3000 + b"]" * 3000 + b"\n"
    section = rng.choice(sorted(tree))
    node = tree[section]
    while isinstance(node, dict) and node and rng.random() < 0.7:
        key = rng.choice(sorted(node))
        if not isinstance(node[key], dict):
            node[key] = rng.choice(WEIRD + TEXT_WEIRD)
            break
        node = node[key]
    else:
        tree[section] = rng.choice(WEIRD)
    return yaml.safe_dump(tree, allow_unicode=True).encode()


def read_config(work: Path) -> None:
    from onboard.config import load_config

    load_config(work / "config.yaml")


OVERRIDE_KEYS = ["rig.fx", "rig.width", "stereo.max_depth_m", "rig.rate_hz", "zenoh.tls", "mavlink.connection",
                 "features.max_keypoints", "loop.min_inliers", "nosuch.key", "rig", "", "a..b", "sim.trajectory.kind"]


def override_case(pristine: Path, _work: Path, rng: random.Random) -> str:
    from onboard.config import ConfigError, load_config

    key = rng.choice(OVERRIDE_KEYS)
    value = rng.choice([str(v) for v in WEIRD + TEXT_WEIRD] + ["[" * 3000 + "]" * 3000, "{a: 1}", "1e9", "-3e-2",
                                                                "!!python/object:os.system", "*alias"])
    try:
        load_config(pristine / "config.yaml", [f"{key}={value}" if rng.random() < 0.9 else value])
    except ConfigError:
        return "rejected"
    return "read"


# -- PLY -----------------------------------------------------------------------------------------
def make_ply(root: Path) -> bytes:
    from onboard.splat import GaussianMap
    from onboard.splat.ply import ply_bytes

    rng = np.random.default_rng(0)
    g = GaussianMap.create(rng.normal(size=(20, 3)), rng.uniform(0.01, 0.1, (20, 3)), rng.uniform(0, 1, (20, 3)),
                           rng.uniform(0.1, 0.9, 20), keyframe_ids=rng.integers(0, 3, 20))
    return ply_bytes(g)


def mutate_ply_header(data: bytes, rng: random.Random) -> bytes:
    head, sep, body = data.partition(b"end_header\n")
    lines = head.split(b"\n")
    i = rng.randrange(len(lines))
    choice = rng.randrange(4)
    if choice == 0:
        lines.insert(i, lines[i])  # a duplicate line (property)
    elif choice == 1 and lines[i].startswith(b"element vertex"):
        lines[i] = b"element vertex " + rng.choice([b"-5", b"1e3", b"abc", b"99999999999", b"0"])
    else:
        words = lines[i].split(b" ")
        words[rng.randrange(len(words))] = rng.choice([b"float", b"double", b"list", b"", b"x" * 40, b"uchar"])
        lines[i] = b" ".join(words)
    return b"\n".join(lines) + sep + body


def ply_case(pristine: bytes, _work: Path, rng: random.Random) -> str:
    from onboard.splat.ply import PlyError, parse_ply

    data = mutate_ply_header(pristine, rng) if rng.random() < 0.4 else mutate_bytes(pristine, rng)
    try:
        parse_ply(data, "map.ply")
    except PlyError as e:
        assert "map.ply" in str(e), e
        return "rejected"
    return "read"


TARGETS = {t.name: t for t in [
    Target("flight folder", make_flight,
           _folder_case(read_flight_folder, lambda p: mutate_json if p.suffix == ".json" else None)),
    Target("Zenoh messages", make_messages, message_case),
    Target("MCAP log", make_log, _folder_case(read_log_folder)),
    Target("KITTI folder", _converted("kitti"), _folder_case(read_kitti_folder, _text_files)),
    Target("EuRoC folder", _converted("euroc"), _folder_case(read_euroc_folder, _text_files)),
    Target("trajectory files", make_trajectories, _folder_case(read_trajectories, _text_files)),
    Target("config file", make_config, _folder_case(read_config, lambda p: mutate_yaml)),
    Target("config overrides", make_config, override_case),
    Target("3DGS PLY", make_ply, ply_case),
]}


class Hang(Exception):
    pass


def _alarm(*_):
    raise Hang()


def run_target(target: Target, cases: int, seed: int, tmp: Path) -> tuple[collections.Counter, collections.Counter,
                                                                          float]:
    """``cases`` seeded cases of ``target``: (counts of read / rejected, other exceptions by kind, seconds)."""
    pristine = target.make(tmp / f"pristine_{abs(hash(target.name))}")
    counts, other = collections.Counter(), collections.Counter()
    signal.signal(signal.SIGALRM, _alarm)
    t0 = time.perf_counter()
    for i in range(cases):
        work = tmp / f"case_{i}"
        signal.alarm(CASE_SECONDS)
        try:
            counts[target.case(pristine, work, random.Random(seed + i))] += 1
        except Hang:
            other["hang"] += 1
        except Exception as e:  # what the parsers must never do: counted and shown
            other[f"{type(e).__name__}: {str(e)[:100]}"] += 1
        finally:
            signal.alarm(0)
        shutil.rmtree(work, ignore_errors=True)
    return counts, other, time.perf_counter() - t0


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", type=int, default=10000, help="per parser")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--only", nargs="*", choices=sorted(TARGETS), help="these parsers only")
    a = p.parse_args(argv)
    rows, findings = [], []
    for name in a.only or TARGETS:
        with tempfile.TemporaryDirectory(prefix="lsg-fuzz-") as tmp:
            counts, other, seconds = run_target(TARGETS[name], a.cases, a.seed, Path(tmp))
        rows.append(f"| {name} | {a.cases} | {counts['read']} | {counts['rejected']} | {sum(other.values())} | "
                    f"{seconds:.0f} |")
        findings += [f"  {name}: {n} x {what}" for what, n in other.most_common(10)]
        print(rows[-1], flush=True)
    print("\n| parser | cases | read | rejected (its InputError) | anything else | s |\n|---|---|---|---|---|---|")
    print("\n".join(rows))
    print("\n".join(findings))


if __name__ == "__main__":
    main()
