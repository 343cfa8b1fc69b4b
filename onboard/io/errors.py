"""Errors and skip accounting shared by the dataset readers."""
from __future__ import annotations

import logging
from pathlib import Path

from ..errors import InputError

log = logging.getLogger("lsg.io")


class DatasetError(InputError):
    """Input that cannot be read; the message names the file (and line, where there is one)."""

    def __init__(self, path: str | Path, message: str, line: int | None = None):
        self.path = str(path)
        self.line = line
        where = f"{path}:{line}" if line is not None else str(path)
        super().__init__(f"{where}: {message}")


class SkipLog:
    """Counts frames a reader skipped and keeps the first reasons (each names file and line)."""

    def __init__(self, keep: int = 50):
        self.count = 0
        self.reasons: list[str] = []
        self._keep = keep

    def add(self, reason: str) -> None:
        self.count += 1
        if len(self.reasons) < self._keep:
            self.reasons.append(reason)
        log.warning("skipped frame: %s", reason)

    def __repr__(self) -> str:
        return f"SkipLog(count={self.count})"


def read_text_file(path: str | Path) -> str:
    """A text file's content; a missing or unreadable file raises DatasetError naming it."""
    try:
        return Path(path).read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(path, f"cannot read: {getattr(e, 'strerror', None) or e}") from None
