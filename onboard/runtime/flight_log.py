"""The onboard flight log: what the process published, in MCAP, viewable in Foxglove beside the input log.

| topic | schema | content |
|---|---|---|
| ``/slam/pose`` | foxglove.PoseInFrame (frame ``world``) | T_world_cam of each estimate (log_time = frame stamp) |
| ``/slam/odometry`` | JSON | per frame: stamp, quality, method, keyframe, inliers, reset_counter, the body pose and velocity sent over MAVLink, latency (receive -> sent) and its stages |
| ``/slam/status`` | JSON | the status the process publishes on Zenoh (counters, tracking state, latency) |

Written to ``<name>.partial`` with a chunk flushed every ``flush_every`` records, renamed on close:
a crash leaves the ``.partial`` file whose complete chunks ``mcap recover`` restores.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from mcap.writer import Writer
from mcap_protobuf.schema import register_schema

from ..geometry.se3 import rot_to_quat

POSE, ODOMETRY, STATUS = "/slam/pose", "/slam/odometry", "/slam/status"


def pose_message(stamp_ns: int, T_world_cam: np.ndarray) -> PoseInFrame:
    msg = PoseInFrame(frame_id="world")
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(int(stamp_ns), 1_000_000_000)
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in T_world_cam[:3, 3])
    w, x, y, z = rot_to_quat(T_world_cam[:3, :3])
    msg.pose.orientation.w, msg.pose.orientation.x, msg.pose.orientation.y, msg.pose.orientation.z = w, x, y, z
    return msg


class FlightLog:
    """Appends the process's outputs to an MCAP file (one writer thread: not thread-safe)."""

    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None, chunk_size: int = 64 * 1024) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._partial = self.path.with_name(self.path.name + ".partial")
        self._file = open(self._partial, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_size)
        self._writer.start(profile="", library="lsg-slam flight log")
        pose_schema = register_schema(self._writer, PoseInFrame)
        json_schema = self._writer.register_schema("lsg.Record", "jsonschema", json.dumps({"type": "object"}).encode())
        self._channels = {
            POSE: self._writer.register_channel(POSE, "protobuf", pose_schema),
            ODOMETRY: self._writer.register_channel(ODOMETRY, "json", json_schema),
            STATUS: self._writer.register_channel(STATUS, "json", json_schema),
        }
        self._metadata = metadata or {}
        self.records = 0

    def _add(self, topic: str, data: bytes, log_time_ns: int) -> None:
        self._writer.add_message(self._channels[topic], log_time=int(log_time_ns), data=data,
                                 publish_time=int(log_time_ns), sequence=self.records)
        self.records += 1

    def pose(self, stamp_ns: int, T_world_cam: np.ndarray, record: dict) -> None:
        """One estimate: the pose (for Foxglove's 3D panel) and its JSON record."""
        self._add(POSE, pose_message(stamp_ns, T_world_cam).SerializeToString(), stamp_ns)
        self._add(ODOMETRY, json.dumps(record, separators=(",", ":")).encode(), stamp_ns)

    def status(self, wall_ns: int, status: dict) -> None:
        self._add(STATUS, json.dumps(status, separators=(",", ":")).encode(), wall_ns)

    def close(self) -> None:
        """Finish the file and give it its final name."""
        if self._file.closed:
            return
        self._writer.add_metadata("lsg-slam.flight-log", {"records": str(self.records), **self._metadata})
        self._writer.finish()
        self._file.close()
        os.replace(self._partial, self.path)


def read_flight_log(path: str | Path) -> dict[str, list[dict]]:
    """The JSON records of a flight log by topic (``/slam/odometry``, ``/slam/status``); for tools and tests."""
    from mcap.reader import make_reader

    out: dict[str, list[dict]] = {ODOMETRY: [], STATUS: []}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(topics=[ODOMETRY, STATUS]):
            out[channel.topic].append(json.loads(message.data))
    return out
