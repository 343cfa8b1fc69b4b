"""The live view: a real Foxglove WebSocket server (foxglove-sdk) and a WebSocket client that subscribes to every
topic and receives each: the left image, the pose, the trajectory, the status and the map's points."""
import json
import struct
import threading
import time

import numpy as np
from websockets.sync.client import connect

from onboard.config import ViewerConfig
from onboard.geometry.se3 import make_pose
from onboard.runtime.live_view import LiveView
from onboard.submap.store import SubmapStore, open_flight

from .submap_fixtures import flight_config, make_submap

TOPICS = {"/camera/left", "/slam/pose", "/slam/trajectory", "/slam/status", "/map/points"}


def test_a_foxglove_client_receives_every_topic(tmp_path):
    cfg = flight_config()
    open_flight(tmp_path, cfg)
    SubmapStore(tmp_path, cfg.store).write(make_submap(0, gaussians=300))
    view = LiveView(ViewerConfig(foxglove=True, port=0, hz=20, image_hz=20), tmp_path)
    stop = threading.Event()

    def frames():  # the frame path, at 20 Hz
        i = 0
        while not stop.is_set():
            image = np.full((48, 64), i % 255, np.uint8)
            view.offer(i * 50_000_000, image, make_pose(np.eye(3), [0.1 * i, 0, 0]))
            view.offer_status({"tracking": "ok", "frame": i})
            i += 1
            time.sleep(0.05)

    feeder = threading.Thread(target=frames, daemon=True)
    feeder.start()
    got: dict[str, bytes] = {}
    try:
        with connect(f"ws://127.0.0.1:{view.port}", subprotocols=["foxglove.sdk.v1"], open_timeout=5) as ws:
            channels: dict[int, str] = {}
            subscriptions: dict[int, str] = {}
            deadline = time.monotonic() + 15
            while (set(got) != TOPICS) and time.monotonic() < deadline:
                message = ws.recv(timeout=5)
                if isinstance(message, str):
                    m = json.loads(message)
                    if m.get("op") == "advertise":
                        new = [c for c in m["channels"] if c["topic"] in TOPICS and c["id"] not in channels]
                        channels.update({c["id"]: c["topic"] for c in new})
                        subs = [{"id": 100 + c["id"], "channelId": c["id"]} for c in new]
                        subscriptions.update({100 + c["id"]: c["topic"] for c in new})
                        if subs:
                            ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                elif message[0] == 1:  # message data: opcode, subscription id, log time, payload
                    sub_id = struct.unpack_from("<I", message, 1)[0]
                    got.setdefault(subscriptions.get(sub_id, "?"), message[13:])
    finally:
        stop.set()
        feeder.join(2)
        view.close()
    assert set(got) >= TOPICS, sorted(got)
    assert json.loads(got["/slam/status"])["tracking"] == "ok"
    assert view.sent["image"] >= 1 and view.sent["points"] >= 1
