"""MAVLink output: camera -> FRD conversion with known rotations, covariance and quality, real UDP."""
import math
import time

import numpy as np
import pytest

from onboard.config import FORWARD_CAMERA_T_BODY_CAM, MavlinkConfig
from onboard.geometry.se3 import make_pose, quat_to_rot, so3_exp
from onboard.runtime.mavlink_out import (FrdConverter, MavlinkSender, mavlink_quality, pose_covariance,
                                         quaternion_to_euler)
from tools.mavlink_listener import MavlinkListener

T_BODY_CAM = np.array(FORWARD_CAMERA_T_BODY_CAM)


def _cam_pose_of_body(T_local_body):
    """The camera pose (world = the first camera) that a body pose in the local FRD frame implies."""
    return np.linalg.inv(T_BODY_CAM) @ T_local_body @ T_BODY_CAM


def test_camera_forward_motion_is_body_forward():
    frd = FrdConverter(T_BODY_CAM)
    frd.convert(0, np.eye(4))
    # the camera moves 1 m along its optical axis (z) in 0.5 s
    b = frd.convert(500_000_000, make_pose(np.eye(3), [0, 0, 1.0]))
    np.testing.assert_allclose(b.position, [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(b.velocity, [2, 0, 0], atol=1e-12)
    np.testing.assert_allclose(b.quaternion, [1, 0, 0, 0], atol=1e-12)


def test_camera_moving_down_its_image_is_body_down_and_right_is_right():
    frd = FrdConverter(T_BODY_CAM)
    frd.convert(0, np.eye(4))
    b = frd.convert(1_000_000_000, make_pose(np.eye(3), [0.5, 2.0, 0]))  # camera x right, y down
    np.testing.assert_allclose(b.position, [0, 0.5, 2.0], atol=1e-12)


def test_yaw_right_of_the_camera_is_positive_body_yaw():
    frd = FrdConverter(T_BODY_CAM)
    frd.convert(0, np.eye(4))
    # the body yaws 30 degrees to the right (about body z = down): the camera turns about its own y (down)
    R_body = so3_exp([0, 0, math.radians(30)])
    b = frd.convert(1_000_000_000, _cam_pose_of_body(make_pose(R_body, [0, 0, 0])))
    roll, pitch, yaw = quaternion_to_euler(b.quaternion)
    assert abs(roll) < 1e-9 and abs(pitch) < 1e-9 and yaw == pytest.approx(math.radians(30))
    np.testing.assert_allclose(b.angular_rate, [0, 0, math.radians(30)], atol=1e-9)


def test_a_pitched_up_body_reports_positive_pitch_and_its_quaternion():
    frd = FrdConverter(T_BODY_CAM)
    frd.convert(0, np.eye(4))
    R_body = so3_exp([0, math.radians(10), 0])  # nose up about body y (right)
    b = frd.convert(1_000_000_000, _cam_pose_of_body(make_pose(R_body, [1.0, 0, -0.5])))
    np.testing.assert_allclose(quat_to_rot(b.quaternion), R_body, atol=1e-12)
    assert quaternion_to_euler(b.quaternion)[1] == pytest.approx(math.radians(10))
    np.testing.assert_allclose(b.position, [1.0, 0, -0.5], atol=1e-12)


def test_the_local_frame_is_the_first_body_pose_wherever_the_world_is():
    frd = FrdConverter(T_BODY_CAM)
    T0 = make_pose(so3_exp([0.3, -0.2, 1.0]), [5.0, -3.0, 2.0])
    first = frd.convert(0, T0)
    np.testing.assert_allclose(first.position, 0, atol=1e-12)
    assert np.isnan(first.velocity).all()
    b = frd.convert(100_000_000, T0 @ make_pose(np.eye(3), [0, 0, 0.1]))
    np.testing.assert_allclose(b.position, [0.1, 0, 0], atol=1e-12)


def test_quality_and_covariance_follow_the_estimator():
    cfg = MavlinkConfig()
    assert mavlink_quality(1.0) == 100 and mavlink_quality(0.426) == 43 and mavlink_quality(-1) == -1
    good, poor = pose_covariance(1.0, cfg), pose_covariance(0.25, cfg)
    assert len(good) == 21 and good[0] == pytest.approx(0.02**2) and poor[0] == pytest.approx(16 * 0.02**2)
    assert good[1] == 0 and good[6] == pytest.approx(0.02**2)  # upper triangle: index 6 is (1, 1)
    assert math.isnan(pose_covariance(-1.0, cfg)[0])


def test_odometry_reaches_a_pymavlink_receiver_over_udp():
    listener = MavlinkListener("udpin:127.0.0.1:14651").start()
    sender = MavlinkSender(MavlinkConfig(connection="udpout:127.0.0.1:14651", vision_position_estimate=True), T_BODY_CAM)
    try:
        sender.heartbeat(now=1e9)
        for i in range(5):
            sender.send_pose(i * 100_000_000, make_pose(np.eye(3), [0, 0, 0.1 * i]), 0.8, 2)
        deadline = time.time() + 3
        while len(listener.of_type("ODOMETRY")) < 5 and time.time() < deadline:
            time.sleep(0.02)
    finally:
        sender.close()
        listener.stop()
    odo = listener.of_type("ODOMETRY")
    assert len(odo) == 5 and all(m["mavlink_version"] == 2 for m in odo)
    last = odo[-1]
    assert last["frame_id"] == 20 and last["child_frame_id"] == 12  # LOCAL_FRD, BODY_FRD
    assert last["x"] == pytest.approx(0.4) and last["vx"] == pytest.approx(1.0)
    assert last["quality"] == 80 and last["reset_counter"] == 2 and last["estimator_type"] == 2
    assert last["time_usec"] == 400_000
    assert np.linalg.norm(last["q"]) == pytest.approx(1.0)
    hb = listener.of_type("HEARTBEAT")
    assert hb and hb[0]["type"] == 18 and hb[0]["source"] == [1, 197]
    assert len(listener.of_type("VISION_POSITION_ESTIMATE")) == 5


def test_an_absent_peer_is_counted_not_raised():
    sender = MavlinkSender(MavlinkConfig(connection="udpout:127.0.0.1:14652"), T_BODY_CAM)
    for i in range(3):
        sender.send_pose(i, np.eye(4), 1.0, 0)
    assert sender.sent + sender.errors == 3
    sender.close()


def test_a_missing_serial_port_is_a_clear_error():
    with pytest.raises(ValueError, match="cannot open MAVLink connection '/dev/ttyDOESNOTEXIST.*could not open port"):
        MavlinkSender(MavlinkConfig(connection="/dev/ttyDOESNOTEXIST,57600"), T_BODY_CAM)


def test_odometry_goes_out_on_a_serial_line():
    """A pseudo-terminal stands for the autopilot's serial port (pyserial opens it like a UART)."""
    import os
    import select

    from pymavlink.dialects.v20 import common as mavlink2

    master, slave = os.openpty()
    sender = MavlinkSender(MavlinkConfig(connection=f"{os.ttyname(slave)},921600"), T_BODY_CAM)
    try:
        sender.send_pose(0, np.eye(4), 1.0, 0)
        sender.send_pose(100_000_000, make_pose(np.eye(3), [0, 0, 0.2]), 0.9, 1)
        data, deadline = b"", time.time() + 3
        parser = mavlink2.MAVLink(None)
        got = []
        while len(got) < 2 and time.time() < deadline:
            if select.select([master], [], [], 0.1)[0]:
                got += [m for m in parser.parse_buffer(os.read(master, 4096)) or [] if m.get_type() == "ODOMETRY"]
    finally:
        sender.close()
        os.close(master)
        os.close(slave)
    assert len(got) == 2
    assert got[1].x == pytest.approx(0.2) and got[1].quality == 90 and got[1].reset_counter == 1
