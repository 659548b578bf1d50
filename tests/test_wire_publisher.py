"""The publisher's messages as bytes: packed with pymavlink, parsed back, and compared with
values written out here (literal numbers, or the test's own rotation and quaternion)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from uwb2mav.mavlink.mav import mavlink
from uwb2mav.mavlink.ned import quaternion_to_euler, yaw_from_ned, yaw_to_ned
from uwb2mav.mavlink.publisher import (
    ATTITUDE_VARIANCE,
    attitude_of,
    decode_ground_station,
    ground_station_messages,
    pose_message,
    pose_of,
)
from uwb2mav.solver.localization import Solution

NAN = float("nan")
H30 = math.radians(30.0)
COV3 = np.array([[0.0019, -0.00097], [-0.00097, 0.00081]])


def _solution() -> Solution:
    positions = np.array([[0.0, 0.0], [3.0, 0.0], [0.9, 2.7], [3.75, 3.45]])
    covariances = np.array([np.zeros((2, 2)), [[0.00044, 0.0], [0.0, 0.0]], [[0.0012, 0.0003], [0.0003, 0.0009]],
                            COV3])
    return Solution(positions, covariances, np.array([0, 0, 2, 0]), 0.021, ((0, 1), (0, 2)), np.zeros(2))


def _wire(msg) -> object:  # noqa: ANN001
    """Pack as the bridge's system 245/191 would, parse with a fresh parser."""
    sender = mavlink.MAVLink(None, srcSystem=245, srcComponent=191)
    data = msg.pack(sender)
    parser = mavlink.MAVLink(None)
    out = parser.parse_buffer(data)
    assert out is not None and len(out) == 1
    return out[0]


def _rot(heading: float) -> np.ndarray:
    return np.array([[math.cos(heading), math.sin(heading)], [math.sin(heading), -math.cos(heading)]])


def _quat(roll: float, pitch: float, yaw: float) -> list[float]:
    """ZYX Euler to [w, x, y, z], from the product of the three half-angle rotations."""
    def mul(a: list[float], b: list[float]) -> list[float]:
        w1, x1, y1, z1 = a
        w2, x2, y2, z2 = b
        return [w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2]
    qz = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
    qy = [math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0]
    qx = [math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0]
    return mul(mul(qz, qy), qx)


MAV = mavlink.MAVLink(None, srcSystem=245, srcComponent=191)


def test_pose_of_heading_height_covariance_and_reset_counter() -> None:
    pose = pose_of(_solution(), 3, H30, 1.5, 0.0004, (0.1, -0.2, 0.7), 257)
    assert (pose.north, pose.east, pose.down) == pytest.approx((4.972595, -1.112788, -1.5), abs=1e-6)
    c = _rot(H30) @ COV3 @ _rot(H30).T
    expected = [0.0] * 21
    expected[0], expected[1], expected[6], expected[11] = c[0, 0], c[0, 1], c[1, 1], 0.0004
    expected[15] = expected[18] = expected[20] = 0.05**2
    assert pose.covariance == pytest.approx(expected, abs=1e-12)
    assert pytest.approx(0.0025) == ATTITUDE_VARIANCE
    assert pose.attitude == (0.1, -0.2, 0.7) and pose.reset_counter == 1  # 257 wraps to a uint8
    # at heading 0: north = x, east = -y, and the cross term changes sign
    p0 = pose_of(_solution(), 3, 0.0, 0.0, 0.01, (0.0, 0.0, 0.0), 3)
    assert (p0.north, p0.east, p0.down) == (3.75, -3.45, -0.0)
    assert (p0.covariance[0], p0.covariance[1], p0.covariance[6]) == pytest.approx((0.0019, 0.00097, 0.00081))
    # heading 90: the frame's x axis is east, its y axis north
    p90 = pose_of(_solution(), 1, math.pi / 2, 0.0, 0.01, (0.0, 0.0, 0.0), 0)
    assert (p90.north, p90.east) == pytest.approx((0.0, 3.0), abs=1e-12)
    assert (p90.covariance[0], p90.covariance[6]) == pytest.approx((0.0, 0.00044), abs=1e-12)


@pytest.mark.parametrize("profile", ["ardupilot", "px4"])
def test_odometry_bytes(profile: str) -> None:
    pose = pose_of(_solution(), 2, H30, 1.0, 0.0004, (0.05, -0.1, 2.5), 7)
    msg = _wire(pose_message(MAV, pose, profile, "odometry", time_usec=123_456_789))
    assert msg.get_type() == "ODOMETRY"
    assert msg.get_srcSystem() == 245 and msg.get_srcComponent() == 191
    assert msg.time_usec == 123_456_789
    assert (msg.frame_id, msg.child_frame_id) == (mavlink.MAV_FRAME_LOCAL_FRD, mavlink.MAV_FRAME_BODY_FRD)
    assert (msg.x, msg.y, msg.z) == pytest.approx((2.129423, -1.888269, -1.0), abs=1e-5)
    assert list(msg.q) == pytest.approx(_quat(0.05, -0.1, 2.5), abs=1e-6)
    assert all(math.isnan(v) for v in (msg.vx, msg.vy, msg.vz, msg.rollspeed, msg.pitchspeed, msg.yawspeed))
    assert math.isnan(msg.velocity_covariance[0]) and list(msg.velocity_covariance[1:]) == [0.0] * 20
    c = _rot(H30) @ np.array([[0.0012, 0.0003], [0.0003, 0.0009]]) @ _rot(H30).T
    assert msg.pose_covariance[0] == pytest.approx(c[0, 0], rel=1e-5)
    assert msg.pose_covariance[1] == pytest.approx(c[0, 1], rel=1e-5)
    assert msg.pose_covariance[6] == pytest.approx(c[1, 1], rel=1e-5)
    assert msg.pose_covariance[11] == pytest.approx(0.0004, rel=1e-5)
    assert [msg.pose_covariance[i] for i in (2, 3, 4, 5, 7, 8, 9, 10)] == [0.0] * 8
    assert msg.reset_counter == 7
    assert msg.estimator_type == mavlink.MAV_ESTIMATOR_TYPE_VISION and msg.quality == 100


def test_vision_position_estimate_bytes_and_profile_choice() -> None:
    pose = pose_of(_solution(), 1, H30, 0.5, 0.0004, (0.02, 0.03, -1.2), 300)
    msg = _wire(pose_message(MAV, pose, "ardupilot", "vision_position_estimate", time_usec=42))
    assert msg.get_type() == "VISION_POSITION_ESTIMATE"
    assert msg.usec == 42 and msg.reset_counter == 44  # 300 mod 256
    assert (msg.x, msg.y, msg.z) == pytest.approx((2.598076, 1.5, -0.5), abs=1e-5)
    assert (msg.roll, msg.pitch, msg.yaw) == pytest.approx((0.02, 0.03, -1.2), abs=1e-6)
    assert msg.covariance[0] == pytest.approx(0.00044 * 0.75, rel=1e-5)  # cos^2 30
    assert msg.covariance[1] == pytest.approx(0.00044 * math.sqrt(3) / 4, rel=1e-5)
    assert msg.covariance[6] == pytest.approx(0.00044 * 0.25, rel=1e-5)
    # PX4 never gets VISION_POSITION_ESTIMATE: the same request gives ODOMETRY
    assert _wire(pose_message(MAV, pose, "px4", "vision_position_estimate", time_usec=42)).get_type() == "ODOMETRY"
    before = int(time.time() * 1e6)
    stamped = _wire(pose_message(MAV, pose, "ardupilot", "odometry"))
    assert before <= stamped.time_usec <= int(time.time() * 1e6) + 1


def test_attitude_of() -> None:
    assert attitude_of(None) is None
    att = MAV.attitude_encode(1000, 0.1, -0.2, 1.3, 0.0, 0.0, 0.0)
    assert attitude_of(_wire(att)) == pytest.approx((0.1, -0.2, 1.3), abs=1e-6)


def test_ground_station_messages_round_trip_through_the_monitor_decoder() -> None:
    sol = _solution()
    sol.covariances[1, 1, 1] = NAN
    msgs = [_wire(m) for m in ground_station_messages(MAV, sol, 12.5, {"uwb_rms": 0.021, "t0_hz": 9.8,
                                                                        "a_very_long_name": 1.0})]
    kinds = [m.get_type() for m in msgs]
    assert kinds == ["DEBUG_VECT", "DEBUG_FLOAT_ARRAY"] * 4 + ["NAMED_VALUE_FLOAT"] * 3
    vect = msgs[6]
    assert vect.name == "UWB3" and (vect.x, vect.y, vect.z) == pytest.approx((3.75, 3.45, 0.0))
    assert msgs[4].z == 2.0  # node 2's MIRROR bit
    arr = msgs[7]
    assert arr.name == "UWBCOV" and arr.array_id == 3
    assert list(arr.data[:6]) == pytest.approx([0.0019, -0.00097, 0.00081, 0.0, 0.021, 12.5], rel=1e-5)
    assert list(arr.data[6:]) == [0.0] * 52
    assert math.isnan(msgs[3].data[2]) and msgs[3].data[0] == pytest.approx(0.00044)
    names = [m.name for m in msgs[8:]]
    assert names == ["uwb_rms", "t0_hz", "a_very_lon"]  # ten bytes at most
    view: dict = {}
    for m in msgs:
        decode_ground_station(m, view)
    assert sorted(view["nodes"]) == [0, 1, 2, 3]
    assert view["nodes"][3]["x"] == pytest.approx(3.75) and view["nodes"][3]["y"] == pytest.approx(3.45)
    assert view["nodes"][2]["flags"] == 2 and view["nodes"][3]["t"] == pytest.approx(12.5)
    np.testing.assert_allclose(view["nodes"][3]["cov"], COV3, rtol=1e-5)
    assert view["health"] == pytest.approx({"uwb_rms": 0.021, "t0_hz": 9.8, "a_very_lon": 1.0}, rel=1e-5)
    other: dict = {}
    decode_ground_station(_wire(MAV.debug_vect_encode(b"OTHER", 0, 1.0, 2.0, 3.0)), other)
    decode_ground_station(_wire(MAV.debug_float_array_encode(0, b"NOTCOV", 1, [1.0] * 58)), other)
    assert other == {"nodes": {}}


def test_yaw_between_the_frame_and_ned() -> None:
    # a relative-frame yaw of +30 deg (towards y, the left) at heading 90 is 60 deg east of north
    assert yaw_to_ned(math.radians(30), math.radians(90)) == pytest.approx(math.radians(60))
    assert yaw_from_ned(math.radians(60), math.radians(90)) == pytest.approx(math.radians(30))
    assert yaw_to_ned(math.radians(-170), math.radians(20)) == pytest.approx(math.radians(-170))
    assert quaternion_to_euler(_quat(0.1, -0.2, 2.9)) == pytest.approx((0.1, -0.2, 2.9), abs=1e-9)
    assert quaternion_to_euler(_quat(0.0, math.pi / 2, 0.0))[1] == pytest.approx(math.pi / 2)


def test_pitch_of_a_slightly_long_quaternion_is_clamped_to_ninety_degrees() -> None:
    # |q| a little over 1 (float32 on the wire): 2 (w y - z x) exceeds 1 and asin must not fail
    assert quaternion_to_euler([0.7072, 0.0, 0.7072, 0.0])[1] == pytest.approx(math.pi / 2)
    assert quaternion_to_euler([0.7072, 0.0, -0.7072, 0.0])[1] == pytest.approx(-math.pi / 2)


def test_ground_station_stamps_and_non_finite_values() -> None:
    sol = _solution()
    sol.covariances[2, 0, 0] = math.inf  # a runaway covariance goes out as NaN, never inf
    before_us, before_ms = time.time() * 1e6, time.monotonic() * 1000
    msgs = [_wire(m) for m in ground_station_messages(MAV, sol, 1.0, {"uwb_hz": 10.0})]
    after_us, after_ms = time.time() * 1e6, time.monotonic() * 1000
    vect, arr, named = msgs[0], msgs[5], msgs[-1]
    assert before_us - 1 <= vect.time_usec <= after_us + 1 and before_us - 1 <= arr.time_usec <= after_us + 1
    assert int(before_ms) - 1 <= named.time_boot_ms <= int(after_ms) + 1  # wraps at 2^32 ms (49 days)
    assert math.isnan(arr.data[0]) and arr.data[2] == pytest.approx(0.0009)


def test_monitor_decoder_takes_each_message_on_its_own() -> None:
    view: dict = {}
    decode_ground_station(_wire(MAV.debug_float_array_encode(0, b"UWBCOV", 5, [0.1, 0.2, 0.3, 4.0, 0.0, 7.5]
                                                              + [0.0] * 52)), view)
    assert view["nodes"][5]["flags"] == 4 and view["nodes"][5]["t"] == 7.5  # a node first seen by its covariance
    np.testing.assert_allclose(view["nodes"][5]["cov"], [[0.1, 0.2], [0.2, 0.3]], rtol=1e-6)
    decode_ground_station(_wire(MAV.debug_vect_encode(b"UWB6", 0, 1.0, 2.0, 8.0)), view)
    assert view["nodes"][6] == {"x": 1.0, "y": 2.0, "flags": 8}
    decode_ground_station(_wire(MAV.debug_vect_encode(b"ABC12", 0, 1.0, 2.0, 3.0)), view)  # not a UWB node
    assert sorted(view["nodes"]) == [5, 6]


def test_messages_as_built_before_packing() -> None:
    """The objects themselves, as an in-process consumer sees them: pymavlink keeps what it is
    given until it packs, so fixed-size fields must already have their wire size."""
    sol = _solution()
    msgs = ground_station_messages(MAV, sol, 1.0, {"a_very_long_name": 1.0})
    assert msgs[-1].name == "a_very_lon" and all(len(m.data) == 58 for m in msgs[1:8:2])
    odo = pose_message(MAV, pose_of(sol, 1, 0.0, 0.0, 0.01, (0.0, 0.0, 0.0), 0), "px4", "odometry", time_usec=1)
    assert len(odo.velocity_covariance) == 21 and len(odo.pose_covariance) == 21
    view: dict = {}
    for m in msgs:
        decode_ground_station(m, view)
    assert sorted(view["nodes"]) == [0, 1, 2, 3] and view["health"] == {"a_very_lon": 1.0}
    assert view["nodes"][2]["flags"] == 2
