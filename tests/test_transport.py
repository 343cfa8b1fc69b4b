import time

import numpy as np
import pytest

from onboard.config import ConfigError, ZenohConfig, load_config
from onboard.runtime.messages import FrameMessage, decode_frame, encode_frame
from onboard.runtime.transport import keys, open_session


@pytest.mark.parametrize("listener_shm, talker_shm", [(True, True), (False, False), (True, False)])
def test_stereo_frames_cross_zenoh_on_loopback(listener_shm, talker_shm):
    """Frames arrive whole and in order; through shared memory when both sessions have it on, over the socket when
    either has it off."""
    listen = open_session(ZenohConfig(listen=["tcp/127.0.0.1:17448"], shared_memory=listener_shm))
    talk = open_session(ZenohConfig(connect=["tcp/127.0.0.1:17448"], shared_memory=talker_shm))
    got, via_shm = [], []
    k = keys("testdrone")

    def on_frame(sample):
        via_shm.append(sample.payload.as_shm() is not None)
        got.append(decode_frame(sample.payload.to_bytes()))

    sub = listen.declare_subscriber(k["stereo"], on_frame)
    try:
        pub = talk.declare_publisher(k["stereo"])
        rng = np.random.default_rng(0)
        frames = [FrameMessage(i, rng.integers(0, 255, (480, 640), dtype=np.uint8),
                               rng.integers(0, 255, (480, 640), dtype=np.uint8)) for i in range(5)]
        deadline = time.time() + 5.0
        while not got and time.time() < deadline:  # wait for the route to be up
            pub.put(encode_frame(frames[0]))
            time.sleep(0.1)
        got.clear()
        via_shm.clear()
        for f in frames:
            pub.put(encode_frame(f))
        deadline = time.time() + 5.0
        while len(got) < 5 and time.time() < deadline:
            time.sleep(0.02)
        assert [g.stamp_ns for g in got] == [0, 1, 2, 3, 4]
        np.testing.assert_array_equal(got[3].left, frames[3].left)
        assert set(via_shm) == {listener_shm and talker_shm}
    finally:
        sub.undeclare()
        talk.close()
        listen.close()


def test_bad_endpoint_and_prefix_are_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="cannot open Zenoh session"):
        open_session(ZenohConfig(listen=["nonsense/abc"]))
    p = tmp_path / "c.yaml"
    p.write_text("rig: {width: 64, height: 48, fx: 50.0, fy: 50.0, cx: 32.0, cy: 24.0, baseline_m: 0.1}\n"
                 "zenoh: {prefix: 'drone/*'}\n")
    with pytest.raises(ConfigError, match="zenoh.prefix"):
        load_config(p)
