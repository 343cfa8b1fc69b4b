"""Open any supported stereo sequence by looking at what the path is."""
from __future__ import annotations

from pathlib import Path

from ..errors import InputError
from .errors import DatasetError
from .euroc import EurocReader
from .frames import StereoSequence
from .kitti import KittiReader
from .mcap_log import McapLogReader

KINDS = ("auto", "mcap", "kitti", "euroc")


def detect_kind(path: str | Path) -> str:
    """'mcap' for a .mcap file, 'euroc' for an ASL folder, 'kitti' for a KITTI odometry folder."""
    p = Path(path)
    if p.is_file() or p.suffix == ".mcap":
        return "mcap"
    if (p / "mav0" / "cam0").is_dir() or (p / "cam0" / "data.csv").exists():
        return "euroc"
    if (p / "sequences").is_dir() or (p / "calib.txt").exists():
        return "kitti"
    raise DatasetError(p, "not a recognized sequence (an .mcap log, a EuRoC ASL folder or a KITTI odometry folder)")


def open_sequence(path: str | Path, kind: str = "auto", sequence: str = "00", color: bool = False) -> StereoSequence:
    """A reader for ``path``; ``sequence`` and ``color`` apply to KITTI folders."""
    if kind not in KINDS:
        raise InputError(f"unknown sequence kind {kind!r}; expected one of {KINDS}")
    kind = detect_kind(path) if kind == "auto" else kind
    if kind == "mcap":
        return McapLogReader(path)
    if kind == "euroc":
        return EurocReader(path)
    return KittiReader(path, sequence=sequence, color=color)
