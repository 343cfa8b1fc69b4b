"""MAVLink output: camera -> FRD conversion with known rotations, covariance and quality, real UDP."""
import math
import time

import numpy as np
import pytest

from onboard.config import FORWARD_CAMERA_T_BODY_CAM, MavlinkConfig
from onboard.geometry.se3 import make_pose, quat_to_rot, so3_exp
from onboard.runtime.mavlink_out import (FrdConverter, MavlinkSender, mavlink_quality, pose_covariance,
                                         quaternion_to_euler, tilt)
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
    assert last["x"] == pytest.approx(0.4) and last["vx"] == pytest.approx(1.0)  # a straight line: the fit's slope
    assert 0 < last["velocity_covariance"][0] < 1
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


# -- the gravity-aligned local frame ---------------------------------------------------------------
MOUNT = np.array(make_pose(tilt(math.radians(3.0), math.radians(-19.0)), [0.1, 0.0, 0.05]) @ T_BODY_CAM)
"""A camera pitched 19 degrees down and rolled 3 degrees in the body, 10 cm ahead and 5 cm below its origin."""


def _camera_poses(body_poses_local, mount):
    """Camera poses in the odometry's world (its first camera frame) for body poses in the true local FRD frame."""
    first = body_poses_local[0] @ mount
    return [np.linalg.inv(first) @ B @ mount for B in body_poses_local]


def test_the_local_frame_is_gravity_aligned_for_a_tilted_rolled_camera():
    yaw = tilt(0, 0, math.radians(40))
    bodies = [np.eye(4), make_pose(yaw, [1.0, 0.5, 0.8])]  # level at start, then forward, right and 0.8 m down
    frd = FrdConverter(MOUNT)
    sent = [frd.convert(i * 100_000_000, T) for i, T in enumerate(_camera_poses(bodies, MOUNT))]
    np.testing.assert_allclose(sent[1].position, [1.0, 0.5, 0.8], atol=1e-9)  # z is along gravity
    np.testing.assert_allclose(quat_to_rot(sent[1].quaternion), yaw, atol=1e-9)
    # the old way: a camera taken as looking straight ahead puts every pose in a frame tilted by 19 degrees
    wrong = FrdConverter(T_BODY_CAM)
    off = [wrong.convert(i * 100_000_000, T) for i, T in enumerate(_camera_poses(bodies, MOUNT))]
    assert abs(off[1].position[2] - 0.8) > 0.2


def test_the_autopilots_attitude_levels_a_tilted_start_and_a_reinitialisation_realigns():
    start = make_pose(tilt(math.radians(5.0), math.radians(-4.0), 0.0), [0, 0, 0])  # parked on a slope
    bodies = [start, make_pose(tilt(0, 0, 0.3), [2.0, 0.0, 1.0])]
    frd = FrdConverter(MOUNT)
    frd.align(math.radians(5.0), math.radians(-4.0))  # the autopilot's ATTITUDE at start
    cams = _camera_poses(bodies, MOUNT)
    first = frd.convert(0, cams[0])
    np.testing.assert_allclose(quat_to_rot(first.quaternion), start[:3, :3], atol=1e-9)
    np.testing.assert_allclose(frd.convert(100_000_000, cams[1]).position, [2.0, 0.0, 1.0], atol=1e-9)
    assert frd.alignment == "the autopilot's attitude"
    # the odometry re-initialised with its attitude 2 degrees off: the next attitude re-aligns, position and yaw kept
    drifted = cams[1] @ make_pose(so3_exp([math.radians(2.0), 0, 0]), [0, 0, 0])
    before = frd.convert(200_000_000, drifted)
    frd.reset()
    frd.align(0.0, 0.0)  # the autopilot says: level
    after = frd.convert(300_000_000, drifted)
    roll, pitch, yaw = quaternion_to_euler(after.quaternion)
    assert abs(roll) < 1e-9 and abs(pitch) < 1e-9
    assert yaw == pytest.approx(quaternion_to_euler(before.quaternion)[2], abs=1e-9)
    np.testing.assert_allclose(after.position, before.position, atol=1e-9)


def test_the_velocity_fit_beats_the_two_pose_difference_on_a_simulated_flight():
    from onboard.config import load_config
    from tools.sim.trajectories import simulated_trajectory

    from .conftest import REPO

    stamps, poses, _ = simulated_trajectory(load_config(REPO / "configs" / "sim_indoor.yaml",
                                                        ["sim.trajectory.num_frames=600"]))
    rng = np.random.default_rng(0)
    noisy = poses.copy()
    noisy[:, :3, 3] += rng.normal(0, 0.005, (len(poses), 3))  # 5 mm of pose jitter, as the odometry has
    t = (stamps - stamps[0]) / 1e9
    truth = np.gradient(poses[:, :3, 3], t, axis=0)  # world frame
    errors = {}
    for window in (0.0, 0.4):
        frd = FrdConverter(np.eye(4), window, position_sigma_m=0.005)
        err, sig = [], []
        for i, (s, T) in enumerate(zip(stamps, noisy)):
            b = frd.convert(int(s), T)
            if i >= 10:
                R_local_body = quat_to_rot(b.quaternion)
                v_world = poses[0][:3, :3] @ R_local_body @ b.velocity  # local = the first camera frame here
                err.append(np.linalg.norm(v_world - truth[i]))
                sig.append(b.velocity_sigma)
        errors[window] = float(np.sqrt(np.mean(np.square(err))))
        assert 0.5 < np.median(sig) / errors[window] < 2.5, (window, np.median(sig), errors[window])  # it says how good
    # V1_02 is an agile flight: the fit trades noise for lag (0.2 s: as noisy as the difference, 0.8 s: lagging)
    assert errors[0.4] < 0.13 and errors[0.4] < errors[0.0] / 2, errors


def test_quality_never_reads_as_unknown():
    assert mavlink_quality(0.0) == 1 and mavlink_quality(0.004) == 1 and mavlink_quality(1.0) == 100
    assert mavlink_quality(-1.0) == -1


def test_the_sender_takes_the_attitude_from_the_autopilot_over_udp():
    from .autopilot_peer import FakeAutopilot

    peer = FakeAutopilot(14671, fuses=True, roll_deg=6.0, pitch_deg=-2.0)
    sender = MavlinkSender(MavlinkConfig(connection="udpout:127.0.0.1:14671", set_origin=[47.4, 8.5, 400.0]),
                           T_BODY_CAM)
    try:
        deadline = time.time() + 5
        while sender.link.fresh_attitude() is None and time.time() < deadline:
            sender.heartbeat(now=time.monotonic() * 10)
            time.sleep(0.05)
        body = sender.send_pose(0, np.eye(4), 1.0, 0)
        roll, pitch, _ = quaternion_to_euler(body.quaternion)
        assert roll == pytest.approx(math.radians(6.0), abs=1e-6) and pitch == pytest.approx(math.radians(-2.0), abs=1e-6)
        time.sleep(0.3)
        assert peer.origin == pytest.approx((47.4, 8.5, 400.0), abs=1e-6)
        assert 30 in peer.interval_requests  # ATTITUDE asked for
    finally:
        sender.close()
        peer.close()
