"""Dataset converters: any readable sequence (KITTI folder, EuRoC folder, MCAP log) to an MCAP
log, a KITTI odometry folder or a EuRoC ASL folder."""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Iterator, Optional

from onboard.io.euroc import write_euroc
from onboard.io.frames import StereoFrame, StereoSequence
from onboard.io.kitti import write_kitti
from onboard.io.mcap_log import McapLogWriter
from onboard.io.sequences import open_sequence
from onboard.errors import InputError

TARGETS = ("mcap", "kitti", "euroc")


def _counted(seq: StereoSequence, progress: Optional[Callable[[int, int], None]]) -> Iterator[StereoFrame]:
    for n, frame in enumerate(seq, start=1):
        if progress is not None:
            progress(n, len(seq))
        yield frame


def convert(src: str | Path, dst: str | Path, to: str, src_kind: str = "auto", sequence: str = "00",
            color: bool = False, image_format: str = "png",
            progress: Optional[Callable[[int, int], None]] = None) -> dict:
    """Convert ``src`` into ``dst`` (a .mcap file, or a folder for kitti / euroc).

    Returns {"frames": written, "skipped": count, "skip_reasons": [...]}.
    """
    if to not in TARGETS:
        raise InputError(f"unknown target {to!r}; expected one of {TARGETS}")
    seq = open_sequence(src, src_kind, sequence=sequence, color=color)
    frames = _counted(seq, progress)
    if to == "mcap":
        with McapLogWriter(dst, image_format=image_format, metadata={"converted_from": str(src)}) as log:
            for f in frames:
                log.write(f)
        n = log.frames
    elif to == "kitti":
        n = write_kitti(frames, dst, sequence=sequence)
    else:
        n = write_euroc(frames, dst)
    return {"frames": n, "skipped": seq.skipped.count, "skip_reasons": seq.skipped.reasons}
