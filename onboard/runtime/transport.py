"""Zenoh sessions and key expressions of the onboard system."""
from __future__ import annotations

import json

import zenoh

from ..config import ZenohConfig
from .realtime import RealtimeSection, promote_zenoh_threads, warn_normal_priority
from ..config import ConfigError


def keys(prefix: str) -> dict[str, str]:
    """The key expressions under a vehicle prefix."""
    return {"stereo": f"{prefix}/camera/stereo", "pose": f"{prefix}/slam/pose", "status": f"{prefix}/slam/status"}


def zenoh_config(cfg: ZenohConfig) -> zenoh.Config:
    """The project's Zenoh settings as a zenoh.Config."""
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(cfg.mode))
    c.insert_json5("scouting/multicast/enabled", json.dumps(cfg.scouting))
    c.insert_json5("transport/shared_memory/enabled", json.dumps(cfg.shared_memory))
    if cfg.connect:
        c.insert_json5("connect/endpoints", json.dumps(cfg.connect))
    if cfg.listen:
        c.insert_json5("listen/endpoints", json.dumps(cfg.listen))
    if cfg.tls:
        c.insert_json5("transport/link/tls", json.dumps(cfg.tls))
    return c


def open_session(cfg: ZenohConfig) -> zenoh.Session:
    """Open a Zenoh session; a bad endpoint or setting raises ValueError naming it. With
    ``cfg.realtime_priority``, Zenoh's threads (made now, from this thread, or already there) run SCHED_FIFO."""
    with RealtimeSection(cfg.realtime_priority, "Zenoh's threads") as refused:
        try:
            session = zenoh.open(zenoh_config(cfg))
        except Exception as e:  # zenoh raises its own ZError for bad endpoints
            raise ConfigError(f"cannot open Zenoh session (mode {cfg.mode}, connect {cfg.connect}, "
                             f"listen {cfg.listen}): {e}") from None
    if cfg.realtime_priority is not None and refused is None:
        refused = promote_zenoh_threads(cfg.realtime_priority)
        if refused:
            warn_normal_priority(refused, "Zenoh's threads")
    return session
