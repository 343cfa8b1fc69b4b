"""A Foxglove WebSocket client as its own program (a team watching the flight from the ground): subscribes to every
channel the server advertises and reads all it gets until SIGTERM, then prints how many binary messages it read.

    python -m tools.bench.foxglove_client PORT      # prints "subscribed" once it has subscribed
"""
from __future__ import annotations

import argparse
import json
import signal
import threading

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect


def read_all(port: int, stop: threading.Event, on_subscribed=None) -> int:
    """Subscribe to every channel of the server on ``port``; read until ``stop`` is set or the server closes.
    Returns the binary (message data) frames read."""
    messages = 0
    with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=10) as ws:
        while not stop.is_set():
            try:
                m = ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            except ConnectionClosed:  # the onboard process stopped (the end of the run)
                break
            if isinstance(m, str):
                d = json.loads(m)
                if d.get("op") == "advertise":
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                        {"id": 1000 + c["id"], "channelId": c["id"]} for c in d["channels"]]}))
                    if on_subscribed is not None:
                        on_subscribed()
            else:
                messages += 1
    return messages


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("port", type=int)
    a = p.parse_args()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    subscribed = threading.Event()

    def announce() -> None:
        if not subscribed.is_set():
            subscribed.set()
            print("subscribed", flush=True)

    print(f"messages {read_all(a.port, stop, announce)}", flush=True)


if __name__ == "__main__":
    main()
