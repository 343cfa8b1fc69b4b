"""Trajectory text files: TUM (``stamp tx ty tz qx qy qz qw``), KITTI (3x4 row-major per line),
EuRoC ground truth (ASL csv, ``ns, p xyz, q wxyz, ...``). Poses are T_world_X (4, 4) float64."""
from __future__ import annotations

from decimal import Decimal, InvalidOperation
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry.se3 import make_pose, orthonormalize, quat_to_rot, rot_to_quat
from .errors import DatasetError, read_text_file

MAX_STAMP_NS = 2 ** 62  # +-146 years around the epoch: any real clock; int64 arithmetic stays safe


def _rows(path: Path, n_min: int, sep: str | None) -> list[tuple[int, list[float], list[str]]]:
    """(line number, floats, raw fields) of the non-comment rows of a text table; DatasetError on bad rows."""
    text = read_text_file(path)
    rows = []
    for no, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split(sep) if sep else s.split()
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            raise DatasetError(path, f"not a number in {s[:60]!r}", line=no) from None
        if len(vals) < n_min or not np.all(np.isfinite(vals[:n_min])):
            raise DatasetError(path, f"expected {n_min} finite numbers, got {len(vals)}", line=no)
        rows.append((no, vals, parts))
    if not rows:
        raise DatasetError(path, "no poses in file")
    return rows


def _in_range(ns: int, text: str, path: Path, line: int) -> int:
    if not -MAX_STAMP_NS <= ns <= MAX_STAMP_NS:
        raise DatasetError(path, f"time stamp {text[:30]!r} out of range", line=line)
    return ns


def _seconds_to_ns(text: str, path: Path, line: int) -> int:
    """Exact decimal seconds -> integer nanoseconds (no float rounding of large stamps)."""
    try:
        return _in_range(int((Decimal(text.strip()) * 1_000_000_000).to_integral_value()), text, path, line)
    except (InvalidOperation, OverflowError, ValueError):  # not a number, infinite, NaN
        raise DatasetError(path, f"bad time stamp {text[:30]!r}", line=line) from None


def _integer_ns(text: str, path: Path, line: int) -> int:
    """An integer nanosecond stamp (EuRoC); a float notation such as 1.4e18 is accepted exactly."""
    try:
        return _in_range(int(Decimal(text.strip()).to_integral_value()), text, path, line)
    except (InvalidOperation, OverflowError, ValueError):
        raise DatasetError(path, f"bad time stamp {text[:30]!r}", line=line) from None


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """TUM file -> (stamps_ns (N,) int64, poses (N, 4, 4))."""
    rows = _rows(Path(path), 8, None)
    stamps = np.array([_seconds_to_ns(raw[0], path, no) for no, _, raw in rows], dtype=np.int64)
    back = np.nonzero(np.diff(stamps) <= 0)[0]
    if len(back):
        raise DatasetError(path, "time stamps must increase (TUM files are in time order)", line=rows[back[0] + 1][0])
    poses = np.array([make_pose(_rotation([v[7], v[4], v[5], v[6]], path, no), v[1:4]) for no, v, _ in rows])
    return stamps, poses


def _rotation(q_wxyz: list[float], path: str | Path, line: int) -> np.ndarray:
    """The rotation of a quaternion (w, x, y, z) of a file's row; a zero quaternion is an error, not a NaN pose."""
    if np.linalg.norm(q_wxyz) < 1e-6:
        raise DatasetError(path, "zero quaternion", line=line)
    return quat_to_rot(q_wxyz)


def write_tum(path: str | Path, stamps_ns: np.ndarray, poses: np.ndarray) -> None:
    lines = []
    for s, T in zip(stamps_ns, poses):
        w, x, y, z = rot_to_quat(T[:3, :3])
        t = T[:3, 3]
        lines.append(f"{int(s) // 1_000_000_000}.{int(s) % 1_000_000_000:09d} "
                     f"{t[0]:.9f} {t[1]:.9f} {t[2]:.9f} {x:.9f} {y:.9f} {z:.9f} {w:.9f}")
    Path(path).write_text("\n".join(lines) + "\n")


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """KITTI poses file -> (N, 4, 4); rotations re-orthonormalized (the files keep 7 digits)."""
    rows = _rows(Path(path), 12, None)
    poses = []
    for no, v, _ in rows:
        if len(v) != 12:
            raise DatasetError(path, f"expected 12 numbers, got {len(v)}", line=no)
        T = np.eye(4)
        T[:3, :] = np.array(v).reshape(3, 4)
        T[:3, :3] = orthonormalize(T[:3, :3])
        poses.append(T)
    return np.array(poses)


def write_kitti_poses(path: str | Path, poses: np.ndarray) -> None:
    Path(path).write_text("\n".join(" ".join(f"{x:.9e}" for x in T[:3, :].ravel()) for T in poses) + "\n")


def read_kitti_times(path: str | Path) -> np.ndarray:
    """KITTI times.txt (seconds, one per line) -> stamps_ns (N,) int64."""
    return np.array([_seconds_to_ns(raw[0], path, no) for no, _, raw in _rows(Path(path), 1, None)],
                    dtype=np.int64)


def write_kitti_times(path: str | Path, stamps_ns: np.ndarray) -> None:
    Path(path).write_text("\n".join(f"{s / 1e9:.9e}" for s in stamps_ns) + "\n")


def read_euroc_groundtruth(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """EuRoC state_groundtruth_estimate0/data.csv -> (stamps_ns (N,), T_world_body (N, 4, 4))."""
    rows = _rows(Path(path), 8, ",")
    stamps = np.array([_integer_ns(raw[0], path, no) for no, _, raw in rows], dtype=np.int64)
    poses = np.array([make_pose(_rotation(v[4:8], path, no), v[1:4]) for no, v, _ in rows])
    order = np.argsort(stamps, kind="stable")
    stamps, poses = stamps[order], poses[order]
    keep = np.concatenate([[True], np.diff(stamps) > 0])
    return stamps[keep], poses[keep]


def write_euroc_groundtruth(path: str | Path, stamps_ns: np.ndarray, poses: np.ndarray) -> None:
    lines = ["#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []"]
    for s, T in zip(stamps_ns, poses):
        q = rot_to_quat(T[:3, :3])
        lines.append(f"{int(s)}," + ",".join(f"{x:.9f}" for x in (*T[:3, 3], *q)))
    Path(path).write_text("\n".join(lines) + "\n")


TRAJECTORY_FORMATS = ("auto", "tum", "kitti", "euroc", "mcap")


def detect_format(path: str | Path) -> str:
    """Guess a trajectory file's format: .mcap, a EuRoC csv (commas), KITTI (12 columns), TUM (8)."""
    path = Path(path)
    if path.suffix == ".mcap":
        return "mcap"
    try:
        with open(path, encoding="utf-8") as f:
            for line in f:
                s = line.strip()
                if s and not s.startswith("#"):
                    break
            else:
                raise DatasetError(path, "empty trajectory file")
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(path, f"cannot read: {getattr(e, 'strerror', None) or e}") from None
    if "," in s:
        return "euroc"
    n = len(s.split())
    if n == 12:
        return "kitti"
    if n == 8:
        return "tum"
    raise DatasetError(path, f"cannot tell the format from a first row of {n} columns (TUM has 8, KITTI 12)")


def load_trajectory(path: str | Path, fmt: str = "auto", times_path: str | Path | None = None,
                    rate_hz: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """Any supported trajectory -> (stamps_ns (N,), T_world_X (N, 4, 4)).

    KITTI files carry no stamps: ``times_path`` gives them (KITTI times.txt), else frame i gets
    i / rate_hz seconds. An .mcap log gives its ground-truth poses.
    """
    if fmt not in TRAJECTORY_FORMATS:
        raise InputError(f"unknown trajectory format {fmt!r}; expected one of {TRAJECTORY_FORMATS}")
    fmt = detect_format(path) if fmt == "auto" else fmt
    if fmt == "tum":
        return read_tum(path)
    if fmt == "euroc":
        return read_euroc_groundtruth(path)
    if fmt == "mcap":
        from .mcap_log import read_ground_truth

        return read_ground_truth(path)
    poses = read_kitti_poses(path)
    if times_path is not None:
        stamps = read_kitti_times(times_path)
        if len(stamps) != len(poses):
            raise DatasetError(times_path, f"{len(stamps)} times for {len(poses)} poses in {path}")
    else:
        stamps = np.arange(len(poses), dtype=np.int64) * int(round(1e9 / rate_hz))
    return stamps, poses
