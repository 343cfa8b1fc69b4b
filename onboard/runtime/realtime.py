"""Real-time scheduling (Linux ``SCHED_FIFO``) for the threads that move frames and poses.

On a companion computer with few cores the estimator keeps every core busy. A thread that wakes to
move a frame (Zenoh's network threads, the camera driver's publishing thread) then waits for a core:
the fair scheduler lets the running compute thread finish its slice, and with a 250 Hz tick that is
up to 4-5 ms (seen in ``sched_switch`` traces on this project's 2-core machine; tools/bench/README.md, onboard
runtime). A ``SCHED_FIFO`` thread preempts fair-class threads at once. These threads move bytes
and block again, so their priority costs the estimator next to nothing.

It needs ``CAP_SYS_NICE`` or an ``RLIMIT_RTPRIO`` of at least the priority (systemd:
``LimitRTPRIO=10``, or ``AmbientCapabilities=CAP_SYS_NICE``). Without it, or off Linux, the threads
stay at normal priority and a warning says why; nothing else changes.
"""
from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Iterator, Optional

from ..io.errors import log

# zenoh-runtime names the threads of its runtimes app-N, acc-N, tx-N, rx-N and net-N.
ZENOH_THREAD = re.compile(r"(app|acc|tx|rx|net)-\d+")
_TASKS = Path("/proc/self/task")


def _set_fifo(tid: int, priority: int) -> Optional[str]:
    """Thread ``tid`` (0: the calling thread) to ``SCHED_FIFO`` at ``priority``; None, or why it was not."""
    if not hasattr(os, "sched_setscheduler"):
        return "real-time scheduling is not available on this platform"
    try:
        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        return (f"SCHED_FIFO {priority} is not permitted: run with CAP_SYS_NICE or an RLIMIT_RTPRIO of at least "
                f"{priority} (systemd: LimitRTPRIO={priority})")
    except ProcessLookupError:  # the thread ended meanwhile
        pass
    return None


def warn_normal_priority(reason: str, what: str) -> None:
    """The warning that ``what`` runs at normal priority, and why."""
    log.warning("%s: normal priority, not real-time: %s; frames and poses may wait for a core while the estimator "
                "is busy", what, reason)


class RealtimeSection:
    """``with section as refused:`` the calling thread runs at ``SCHED_FIFO`` ``priority`` inside the block (threads
    it starts inherit it) and under its previous policy again after it. ``refused`` is None, or why it could not:
    warned the first time, not tried again. Re-usable, e.g. once per frame. ``priority`` None: a no-op."""

    def __init__(self, priority: Optional[int], what: str = "this thread") -> None:
        self.priority, self.what = priority, what
        self.refused: Optional[str] = None
        self._before: Optional[tuple[int, os.sched_param]] = None

    def __enter__(self) -> Optional[str]:
        if self.priority is None or self.refused is not None:
            return self.refused
        self._before = (os.sched_getscheduler(0), os.sched_getparam(0)) if hasattr(os, "sched_getscheduler") else None
        self.refused = _set_fifo(0, self.priority)
        if self.refused is not None:
            self._before = None
            warn_normal_priority(self.refused, self.what)
        return self.refused

    def __exit__(self, *exc) -> None:
        if self._before is not None:
            os.sched_setscheduler(0, *self._before)
            self._before = None


def promote_zenoh_threads(priority: int) -> Optional[str]:
    """Every Zenoh runtime thread of this process to ``SCHED_FIFO`` ``priority`` (the runtimes live as long as
    the process, may predate the session at hand, and add threads as they go). Returns None, or why it could not
    (not warned: the caller says it once)."""
    if not _TASKS.is_dir():
        return "no /proc/self/task: not Linux"
    for tid, name in _threads():
        if ZENOH_THREAD.fullmatch(name):
            reason = _set_fifo(tid, priority)
            if reason:
                return reason
    return None


def zenoh_thread_policies() -> dict[str, int]:
    """How many of this process's Zenoh threads run under each policy, e.g. ``{"SCHED_FIFO 10": 9}``."""
    names = {getattr(os, n): n for n in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE")
             if hasattr(os, n)}
    counts: dict[str, int] = {}
    for tid, name in _threads() if _TASKS.is_dir() else ():
        if ZENOH_THREAD.fullmatch(name):
            try:
                policy, priority = os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority
            except ProcessLookupError:
                continue
            key = names.get(policy, str(policy)) + (f" {priority}" if priority else "")
            counts[key] = counts.get(key, 0) + 1
    return counts


def _threads() -> Iterator[tuple[int, str]]:
    """(thread id, name) of this process's live threads."""
    for entry in _TASKS.iterdir():
        try:
            yield int(entry.name), (entry / "comm").read_text().strip()
        except (FileNotFoundError, ProcessLookupError):  # the thread ended meanwhile
            continue
