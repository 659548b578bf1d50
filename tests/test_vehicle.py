"""Mock ArduPilot and PX4 vehicles: each rule met by a sender that breaks it, over real UDP."""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import pytest

from sitl.vehicle import COPTER_MODES, PX4_MAIN, Faults, MockVehicle, free_udp_ports, px4_custom_mode
from uwb2mav.mavlink.mav import mavlink, mavutil
from uwb2mav.mavlink.ned import euler_to_quaternion

POS_ONLY = 0b110111111000
POS_VEL = 0b110111000000
POS_VEL_ACC = 0b110000000000
POS_VEL_ACC_YAW = 0b100000000000
POS_VEL_ACC_YAW_RATE = 0b010000000000
POS_ACC = 0b110000111000
VEL_ONLY = 0b110111000111


class Harness:
    """A vehicle stepped by hand and a ground-side pymavlink connection talking to it."""

    def __init__(self, flavour: str, **kwargs: object) -> None:
        kwargs.setdefault("ekf_start_s", 0.0)
        port = free_udp_ports(1)[0]
        self.v = MockVehicle(7, port, flavour, **kwargs)  # type: ignore[arg-type]
        self.gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=245, source_component=191)
        self.received: list = []

    def run(self, seconds: float, each: Callable[[float], None] | None = None, dt: float = 0.02) -> None:
        """Advance vehicle time by ``seconds``, calling ``each(t)`` every step, in a little real time."""
        steps = int(round(seconds / dt))
        for _ in range(steps):
            if each is not None:
                each(self.v.t)
            time.sleep(0.0005)
            self.v.step(dt)
            while (msg := self.gcs.recv_msg()) is not None:
                self.received.append(msg)

    def send(self, msg: object) -> None:
        self.gcs.mav.send(msg)

    def odometry(self, x: float = 0.0, y: float = 0.0, yaw: float = 0.0, frame: int = 20, child: int = 12,
                 estimator: int = mavlink.MAV_ESTIMATOR_TYPE_VISION) -> None:
        nan = float("nan")
        self.send(self.gcs.mav.odometry_encode(0, frame, child, x, y, 0.0, euler_to_quaternion(0, 0, yaw),
                                               nan, nan, nan, nan, nan, nan, [0.01] * 21, [nan] * 21, 0,
                                               estimator, 100))

    def setpoint(self, x: float, y: float, z: float, mask: int = POS_ONLY, frame: int = 1, vx: float = 0.0,
                 yaw: float = 0.0, yaw_rate: float = 0.0) -> None:
        self.send(self.gcs.mav.set_position_target_local_ned_encode(0, 7, 1, frame, mask, x, y, z, vx, 0, 0,
                                                                    0, 0, 0, yaw, yaw_rate))

    def command(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.send(self.gcs.mav.command_long_encode(7, 1, command, 0, *p))

    def acks(self, command: int) -> list[int]:
        return [m.result for m in self.received if m.get_type() == "COMMAND_ACK" and m.command == command]

    def close(self) -> None:
        self.v.close()
        self.gcs.close()


@pytest.fixture
def ardupilot():
    h = Harness("ardupilot")
    yield h
    h.close()


@pytest.fixture
def px4():
    h = Harness("px4")
    yield h
    h.close()


def _guided(h: Harness) -> None:
    h.command(mavlink.MAV_CMD_DO_SET_MODE, 1, COPTER_MODES["GUIDED"])
    h.run(0.1)
    assert h.v.mode_name == "GUIDED"


def test_heartbeat_telemetry_and_message_interval(ardupilot: Harness) -> None:
    h = ardupilot
    h.send(h.gcs.mav.heartbeat_encode(18, 8, 0, 0, 4))  # udpin answers only peers that spoke first
    h.run(1.2)
    beats = [m for m in h.received if m.get_type() == "HEARTBEAT"]
    assert beats and beats[0].type == mavlink.MAV_TYPE_QUADROTOR
    assert beats[0].autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert beats[0].get_srcSystem() == 7 and beats[0].get_srcComponent() == 1
    assert beats[0].custom_mode == COPTER_MODES["LOITER"] and not beats[0].base_mode & 128
    assert 10 <= sum(m.get_type() == "LOCAL_POSITION_NED" for m in h.received) <= 14
    kinds = {m.get_type() for m in h.received}
    assert {"EKF_STATUS_REPORT", "EXTENDED_SYS_STATE", "SYS_STATUS"} <= kinds
    h.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 20_000)  # LOCAL_POSITION_NED at 50 Hz
    h.received.clear()
    h.run(1.0)
    assert h.acks(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL) == [mavlink.MAV_RESULT_ACCEPTED]
    assert sum(m.get_type() == "LOCAL_POSITION_NED" for m in h.received) >= 40


def test_ardupilot_setpoints_only_in_guided(ardupilot: Harness) -> None:
    h = ardupilot
    h.run(0.1, lambda t: h.odometry())
    h.setpoint(5, 0, -1)
    h.run(0.1, lambda t: h.odometry())
    assert h.v.counters.setpoints_rejected == 1 and h.v.target_pos is None
    _guided(h)
    h.setpoint(5, 0, -1)
    h.run(0.1, lambda t: h.odometry())
    assert h.v.counters.setpoints_accepted == 1 and h.v.target_pos[0] == 5


def test_ardupilot_unknown_frame_stops_the_vehicle(ardupilot: Harness) -> None:
    h = ardupilot
    _guided(h)
    h.setpoint(0, 0, 0, VEL_ONLY, vx=2.0)
    h.run(0.2, lambda t: h.odometry(*h.v.estimate[:2]))
    assert h.v.target_vel[0] == 2.0
    h.setpoint(3, 0, -1, POS_ONLY, frame=mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT)
    h.run(0.1, lambda t: h.odometry(*h.v.estimate[:2]))
    assert h.v.counters.stops == 1
    assert not h.v.target_vel.any() and h.v.target_pos is not None


def test_ardupilot_type_masks(ardupilot: Harness) -> None:
    h = ardupilot
    _guided(h)
    for mask in (POS_ONLY, POS_VEL, POS_VEL_ACC):
        h.setpoint(1, 2, -1, mask)
    h.setpoint(9, 9, -9, POS_ACC)  # position + acceleration without velocity
    h.run(0.1)
    assert h.v.counters.setpoints_accepted == 3 and h.v.counters.setpoints_rejected == 1
    assert list(h.v.target_pos) == [1, 2, -1]


def _airborne(h: Harness) -> None:
    """Take off to 2 m by the autopilot's rules (landed, GUIDED ignores setpoints; PX4 wants OFFBOARD)."""
    h.run(0.6, lambda t: (h.odometry(), h.setpoint(0, 0, 0)))
    if h.v.flavour == "ardupilot":
        _guided(h)
        h.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        h.run(0.1, lambda t: h.odometry())
        h.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.0)
        h.run(4.0, lambda t: h.odometry(*h.v.estimate[:2]))
    else:
        h.run(0.6, lambda t: (h.odometry(), h.setpoint(0, 0, 0)))
        h.command(mavlink.MAV_CMD_DO_SET_MODE, 1, PX4_MAIN["OFFBOARD"])
        h.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        h.run(4.0, lambda t: (h.odometry(*h.v.estimate[:2]), h.setpoint(0, 0, -2)))
    assert h.v.armed and h.v.true_pos[2] == pytest.approx(-2.0, abs=0.15)


def test_ardupilot_velocity_lapses_after_three_seconds(ardupilot: Harness) -> None:
    h = ardupilot
    _airborne(h)
    h.setpoint(0, 0, 0, VEL_ONLY, vx=1.0)
    h.run(2.5, lambda t: h.odometry(*h.v.estimate[:2]))
    assert h.v.target_vel[0] == 1.0 and h.v.true_vel[0] > 0.5
    h.run(1.0, lambda t: h.odometry(*h.v.estimate[:2]))
    assert not h.v.target_vel.any()
    h.run(2.0, lambda t: h.odometry(*h.v.estimate[:2]))
    assert abs(h.v.true_vel[0]) < 0.2  # it stopped


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_yaw_setpoints_slew_at_sixty_degrees_a_second_and_hold(flavour: str) -> None:
    h = Harness(flavour)
    try:
        _airborne(h)

        def hold(mask: int, **kw: float) -> Callable[[float], None]:
            return lambda t: (h.odometry(*h.v.estimate[:2]), h.setpoint(0, 0, -2, mask, **kw))

        h.run(1.0, hold(POS_VEL_ACC_YAW, yaw=math.radians(90)))
        assert math.degrees(h.v.yaw) == pytest.approx(60, abs=3)  # still slewing
        h.run(1.0, hold(POS_VEL_ACC_YAW, yaw=math.radians(90)))
        assert math.degrees(h.v.yaw) == pytest.approx(90, abs=0.5)
        h.run(1.0, hold(POS_VEL_ACC))  # yaw ignored: the heading holds
        assert math.degrees(h.v.yaw) == pytest.approx(90, abs=0.5)
        h.run(1.0, hold(POS_VEL_ACC_YAW_RATE, yaw_rate=-0.5))
        assert h.v.yaw == pytest.approx(math.radians(90) - 0.5, abs=0.05)
        h.run(1.0, hold(POS_VEL_ACC_YAW, yaw=math.radians(-170)))  # the short way round, through 180
        assert 110 < math.degrees(h.v.yaw) < 130  # 61 + 60 degrees; the long way would read 1
    finally:
        h.close()


def test_ardupilot_odometry_frames_and_health(ardupilot: Harness) -> None:
    h = ardupilot
    h.run(0.2, lambda t: h.odometry(1.0, 2.0, frame=mavlink.MAV_FRAME_LOCAL_NED, child=mavlink.MAV_FRAME_BODY_NED))
    assert h.v.counters.odometry_fused == 0 and h.v.counters.odometry_ignored >= 5
    assert not h.v.ev_healthy()
    h.run(0.2, lambda t: h.odometry(1.0, 2.0))
    assert h.v.ev_healthy() and h.v.estimate[:2].tolist() == pytest.approx([1.0, 2.0])
    h.run(0.28)
    assert h.v.ev_healthy()
    h.run(0.06)
    assert not h.v.ev_healthy()  # 300 ms without data


def test_ardupilot_arming_needs_matching_external_yaw(ardupilot: Harness) -> None:
    h = ardupilot
    _guided(h)
    h.run(0.2, lambda t: h.odometry(yaw=math.radians(25)))
    h.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    h.run(0.1, lambda t: h.odometry(yaw=math.radians(25)))
    assert h.acks(mavlink.MAV_CMD_COMPONENT_ARM_DISARM) == [mavlink.MAV_RESULT_FAILED] and not h.v.armed
    h.run(0.2, lambda t: h.odometry(yaw=math.radians(5)))
    h.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    h.run(0.1, lambda t: h.odometry(yaw=math.radians(5)))
    assert h.acks(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)[-1] == mavlink.MAV_RESULT_ACCEPTED and h.v.armed
    h.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.0)
    h.run(4.0, lambda t: h.odometry(*h.v.estimate[:2], yaw=math.radians(5)))
    assert h.v.true_pos[2] == pytest.approx(-2.0, abs=0.15)


def test_px4_frames(px4: Harness) -> None:
    h = px4
    h.run(1.2, lambda t: (h.odometry(), h.setpoint(0, 0, 0)))
    h.command(mavlink.MAV_CMD_DO_SET_MODE, 1, PX4_MAIN["OFFBOARD"])
    h.run(0.1, lambda t: (h.odometry(), h.setpoint(0, 0, 0)))
    assert h.v.mode_name == "OFFBOARD"
    before = h.v.counters.setpoints_accepted, h.v.counters.setpoints_rejected
    h.setpoint(1, 1, -1, frame=mavlink.MAV_FRAME_LOCAL_OFFSET_NED)
    h.setpoint(1, 1, -1, frame=mavlink.MAV_FRAME_LOCAL_NED)
    h.setpoint(0, 0, 0, VEL_ONLY, frame=mavlink.MAV_FRAME_BODY_NED, vx=0.5)
    h.run(0.04)
    assert h.v.counters.setpoints_rejected - before[1] == 1 and h.v.counters.setpoints_accepted - before[0] == 2


def test_px4_offboard_needs_a_setpoint_stream_and_drops_without_it(px4: Harness) -> None:
    h = px4
    h.setpoint(0, 0, -1)
    h.run(1.5, lambda t: (h.odometry(), h.setpoint(0, 0, -1) if int(round(t * 50)) % 25 == 0 else None))  # 2 Hz
    h.command(mavlink.MAV_CMD_DO_SET_MODE, 1, PX4_MAIN["OFFBOARD"])
    h.run(0.1, lambda t: h.odometry())
    assert h.acks(mavlink.MAV_CMD_DO_SET_MODE) == [mavlink.MAV_RESULT_TEMPORARILY_REJECTED]
    assert h.v.mode_name == "POSCTL"
    h.run(1.2, lambda t: (h.odometry(), h.setpoint(0, 0, -1)))  # 50 Hz
    h.command(mavlink.MAV_CMD_DO_SET_MODE, 1, PX4_MAIN["OFFBOARD"])
    h.run(0.1, lambda t: (h.odometry(), h.setpoint(0, 0, -1)))
    assert h.acks(mavlink.MAV_CMD_DO_SET_MODE)[-1] == mavlink.MAV_RESULT_ACCEPTED
    assert h.v.mode == px4_custom_mode(PX4_MAIN["OFFBOARD"])
    h.run(0.9, lambda t: h.odometry())
    assert h.v.mode_name == "OFFBOARD"
    h.run(0.3, lambda t: h.odometry())
    assert h.v.mode_name == "POSCTL"  # 1 s without setpoints
    beats = [m for m in h.received if m.get_type() == "HEARTBEAT"]
    assert beats[-1].autopilot == mavlink.MAV_AUTOPILOT_PX4


def test_px4_vision_fusion_gaps_and_mocap(px4: Harness) -> None:
    h = px4
    h.run(2.0, lambda t: h.odometry(1.0, 1.0) if int(round(t / 0.02)) % 15 == 0 else None)  # 300 ms gaps
    assert not h.v.ev_fusing and h.v.counters.odometry_fused == 0
    h.run(0.6, lambda t: h.odometry(1.0, 1.0) if int(round(t / 0.02)) % 5 == 0 else None)  # 100 ms
    assert h.v.ev_fusing and h.v.counters.odometry_fused > 0
    h.run(0.3)
    assert h.v.ev_fusing
    h.run(0.15)
    assert not h.v.ev_fusing  # stopped after 400 ms
    before = h.v.counters.odometry_ignored
    h.run(0.6, lambda t: h.odometry(2.0, 2.0, estimator=mavlink.MAV_ESTIMATOR_TYPE_MOCAP))
    assert h.v.counters.odometry_ignored - before >= 25 and not h.v.ev_fusing


def test_fault_injection() -> None:
    lossy = Harness("ardupilot", faults=Faults(loss_percent=50.0))
    try:
        lossy.run(2.0, lambda t: lossy.odometry())
        fused = lossy.v.counters.odometry_fused
        assert 25 <= fused <= 75  # of 100 sent
    finally:
        lossy.close()
    slow = Harness("ardupilot", faults=Faults(latency_s=0.3))
    try:
        slow.odometry(4.0, 0.0)
        slow.run(0.2)
        assert slow.v.counters.odometry_fused == 0
        slow.run(0.2)
        assert slow.v.counters.odometry_fused == 1
    finally:
        slow.close()
    down = Harness("ardupilot", faults=Faults(down_from_s=0.5, down_until_s=1.5))
    try:
        down.run(2.0, lambda t: down.odometry())
        assert 40 <= down.v.counters.odometry_fused <= 55
        beat_times = [m._timestamp for m in down.received if m.get_type() == "HEARTBEAT"]
        assert len(beat_times) == 1  # t = 0 only; the one due at 1.0 s fell in the outage
    finally:
        down.close()


def _texts(h: Harness) -> list[str]:
    return [m.text for m in h.received if m.get_type() == "STATUSTEXT"]


def _last(h: Harness, kind: str) -> object:
    return [m for m in h.received if m.get_type() == kind][-1]


def test_ardupilot_ekf_start_gates_arming_takeoff_and_guided() -> None:
    h = Harness("ardupilot", ekf_start_s=2.0)
    try:
        h.send(h.gcs.mav.heartbeat_encode(18, 8, 0, 0, 4))
        h.command(mavlink.MAV_CMD_DO_SET_MODE, 1, COPTER_MODES["GUIDED"])  # disarmed: any mode (no checks)
        h.run(1.0, lambda t: h.odometry())
        assert h.v.mode_name == "GUIDED" and not h.v.position_ok()
        assert _last(h, "EKF_STATUS_REPORT").flags & mavlink.EKF_CONST_POS_MODE
        assert not _last(h, "SYS_STATUS").onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK
        h.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.0)  # not armed
        h.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        h.run(0.1, lambda t: h.odometry())
        assert h.acks(mavlink.MAV_CMD_NAV_TAKEOFF) == [mavlink.MAV_RESULT_FAILED]
        assert h.acks(mavlink.MAV_CMD_COMPONENT_ARM_DISARM) == [mavlink.MAV_RESULT_FAILED] and not h.v.armed
        assert "Arm: Need Position Estimate" in _texts(h)
        h.run(1.2, lambda t: h.odometry())  # 2 s of external navigation: a position
        assert _last(h, "EKF_STATUS_REPORT").flags & mavlink.EKF_PRED_POS_HORIZ_REL
        assert _last(h, "SYS_STATUS").onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK
        h.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        h.run(0.1, lambda t: h.odometry())
        assert h.acks(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)[-1] == mavlink.MAV_RESULT_ACCEPTED and h.v.armed
        h.setpoint(0, 0, -2, POS_ONLY)  # landed in GUIDED: setpoints do not lift it
        h.run(1.0, lambda t: h.odometry(*h.v.estimate[:2]))
        assert h.v.true_pos[2] == 0.0
        h.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.0)
        h.run(0.2, lambda t: h.odometry(*h.v.estimate[:2]))
        assert h.acks(mavlink.MAV_CMD_NAV_TAKEOFF)[-1] == mavlink.MAV_RESULT_ACCEPTED
        assert _last(h, "EXTENDED_SYS_STATE").landed_state == mavlink.MAV_LANDED_STATE_TAKEOFF
        h.run(4.0, lambda t: h.odometry(*h.v.estimate[:2]))
        assert h.v.true_pos[2] == pytest.approx(-2.0, abs=0.15)
        assert _last(h, "EXTENDED_SYS_STATE").landed_state == mavlink.MAV_LANDED_STATE_IN_AIR
        h.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0)  # in the air: refused without the force value
        h.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0)  # not landed: no second takeoff
        h.run(0.1, lambda t: h.odometry(*h.v.estimate[:2]))
        assert h.acks(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)[-1] == mavlink.MAV_RESULT_FAILED and h.v.armed
        assert h.acks(mavlink.MAV_CMD_NAV_TAKEOFF)[-1] == mavlink.MAV_RESULT_FAILED
        h.run(0.5)  # poses stop: no position, so GUIDED is refused while armed
        h.command(mavlink.MAV_CMD_DO_SET_MODE, 1, COPTER_MODES["LOITER"])
        h.run(0.1)
        assert h.acks(mavlink.MAV_CMD_DO_SET_MODE)[-1] == mavlink.MAV_RESULT_FAILED
        assert "Mode change to LOITER failed: requires position" in _texts(h)
        h.command(mavlink.MAV_CMD_DO_SET_MODE, 1, COPTER_MODES["LAND"])  # LAND needs no position
        h.run(6.0)
        assert h.v.mode_name == "LAND" and h.v.true_pos[2] == 0.0 and not h.v.armed  # disarmed on touchdown
        assert h.v.max_pose_gap_armed_s > 3.0
        assert [c.name for c in h.v.commands][:3] == ["MAV_CMD_DO_SET_MODE", "MAV_CMD_NAV_TAKEOFF",
                                                      "MAV_CMD_COMPONENT_ARM_DISARM"]
        assert not h.v.commands[2].position_ok and h.v.commands[3].position_ok
    finally:
        h.close()


def test_px4_arming_landing_and_disarm_rules() -> None:
    h = Harness("px4", ekf_start_s=1.0)
    try:
        h.run(0.6)  # the land detector needs a moment on the ground
        h.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        h.run(0.1, lambda t: h.odometry())
        assert h.acks(mavlink.MAV_CMD_COMPONENT_ARM_DISARM) == [mavlink.MAV_RESULT_TEMPORARILY_REJECTED]
        assert "Arming denied! Preflight checks have failed" in _texts(h)
        h.run(1.5, lambda t: (h.odometry(), h.setpoint(0, 0, 0)))
        h.command(mavlink.MAV_CMD_DO_SET_MODE, 1, PX4_MAIN["OFFBOARD"])
        h.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        h.run(3.0, lambda t: (h.odometry(*h.v.estimate[:2]), h.setpoint(0, 0, -2)))
        assert h.v.armed and h.v.true_pos[2] == pytest.approx(-2.0, abs=0.2)
        h.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0)
        h.run(0.1, lambda t: (h.odometry(*h.v.estimate[:2]), h.setpoint(0, 0, -2)))
        assert h.acks(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)[-1] == mavlink.MAV_RESULT_DENIED and h.v.armed
        assert "Disarming denied! Not landed" in _texts(h)
        h.command(mavlink.MAV_CMD_NAV_LAND)
        h.run(0.1, lambda t: h.odometry(*h.v.estimate[:2]))
        assert h.acks(mavlink.MAV_CMD_NAV_LAND) == [mavlink.MAV_RESULT_ACCEPTED] and h.v.mode_name == "AUTO_LAND"
        assert _last(h, "HEARTBEAT").custom_mode == px4_custom_mode(PX4_MAIN["AUTO"], 6)
        h.run(4.0, lambda t: h.odometry(*h.v.estimate[:2]))
        assert h.v.true_pos[2] == 0.0 and h.v.armed  # on the ground; COM_DISARM_LAND is 2 s
        h.run(1.5, lambda t: h.odometry(*h.v.estimate[:2]))
        assert not h.v.armed
    finally:
        h.close()


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_reboot_comes_back_disarmed_in_its_boot_mode_with_default_streams(flavour: str) -> None:
    h = Harness(flavour, ekf_start_s=0.5, stream_on_request=True)
    try:
        h.send(h.gcs.mav.heartbeat_encode(18, 8, 0, 0, 4))
        h.run(1.0, lambda t: h.odometry())
        assert {m.get_type() for m in h.received} == {"HEARTBEAT"}  # nothing streams until asked
        h.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 50_000)
        h.run(0.5, lambda t: h.odometry())
        assert sum(m.get_type() == "ATTITUDE" for m in h.received) >= 8
        boot_mode = h.v.mode
        if flavour == "ardupilot":
            _guided(h)
        h.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        h.run(0.1, lambda t: (h.odometry(), h.setpoint(0, 0, 0)))
        assert h.v.armed
        before = len(h.received)
        h.v.reboot()
        h.run(0.5)
        after = h.received[before:]
        assert not h.v.armed and h.v.mode == boot_mode and not h.v.position_ok()
        assert {m.get_type() for m in after} == {"HEARTBEAT"}  # requested intervals forgotten
        assert after[-1].custom_mode == boot_mode and not after[-1].base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    finally:
        h.close()
