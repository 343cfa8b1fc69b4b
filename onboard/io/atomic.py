"""Crash-safe writes: a file or folder is either there whole or not there at all.

A file is written next to its destination, flushed to the disk (``fsync``) and renamed over it; a folder is filled
under a temporary name, its files and itself synced, then renamed into place. A rename is atomic on POSIX file
systems, and the parent folder is synced after it so that the new name survives a power cut.
"""

from __future__ import annotations

import os
from pathlib import Path


def fsync_dir(path: str | Path) -> None:
    """Flush a folder's entries (new, renamed or removed names) to the disk."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_synced(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` and flush it to the disk (no rename: for files inside a folder not yet published)."""
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def replace_file(path: str | Path, data: bytes) -> None:
    """Replace ``path`` by ``data`` atomically: a reader (or a crash) sees the old content or the new, never a mix."""
    path = Path(path)
    partial = path.with_name(f".{path.name}.partial")
    write_synced(partial, data)
    os.replace(partial, path)
    fsync_dir(path.parent)


def publish_dir(staging: str | Path, final: str | Path) -> None:
    """Rename the filled folder ``staging`` to ``final`` (which must not exist) after syncing it."""
    staging, final = Path(staging), Path(final)
    fsync_dir(staging)
    os.rename(staging, final)
    fsync_dir(final.parent)
