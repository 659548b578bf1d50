"""The mock fleet in a child process (sitl.fleet_process): state across the process boundary."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from sitl.fleet_process import ClimbAndDescend, ProcessFleet, VehicleSpec
from sitl.vehicle import free_udp_ports
from uwb2mav.mavlink.mav import mavlink, mavutil


def _wait(predicate, timeout_s: float = 30.0) -> None:  # noqa: ANN001
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "not reached before the deadline"
        time.sleep(0.02)


def test_vehicles_step_in_another_process_and_answer_requests() -> None:
    """Queued sets apply before the first step; kinematics come through shared memory, other state
    and calls by request; after stop the last state answers; the climb program flies in the child."""
    a, b = free_udp_ports(2)
    fleet = ProcessFleet([VehicleSpec(1, a, "ardupilot", (1.0, 2.0, 0.0)), VehicleSpec(2, b, "px4")],
                         programs={2: ClimbAndDescend(1.0, 1.0, 0.5)})
    v1, v2 = fleet.vehicles
    assert v1.true_pos.tolist() == [1.0, 2.0, 0.0]  # before start: the spec's position
    v1.update(arm_refusals=2, yaw=0.3)
    with fleet:
        assert v1.arm_refusals == 2 and v1.yaw == pytest.approx(0.3)
        assert fleet._process.pid != os.getpid()
        # each (vehicle time, wall time of that step) pair is the child's own, read from shared memory:
        # a loaded machine's delay in this process between asking and looking at the clock is not in it
        start_t, start_wall, _, _ = v1.kinematics()
        _wait(lambda: v1.t - start_t >= 0.5)
        fleet_t, stepped, _, _ = v1.kinematics()
        assert fleet_t - start_t == pytest.approx(stepped - start_wall, abs=0.2)  # its clock keeps the wall's
        assert v1.call("position_ok") is False and v1.mode_name == "LOITER"
        # a real UDP peer: the vehicle's HEARTBEAT arrives, the COMMAND_LONG is answered
        gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{a}", source_system=255, source_component=190)
        try:
            gcs.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=20.0)
            assert ack is not None and ack.result == mavlink.MAV_RESULT_FAILED  # a cold IMU: "Gyros inconsistent"
        finally:
            gcs.close()
        _wait(lambda: v1.arm_refusals == 1)
        # the program arms vehicle 2 and climbs it to 1 m on its own clock
        _wait(lambda: v2.true_pos[2] < -0.9)
        assert v2.armed and v2.true_vel[2] < 0
        with pytest.raises(AttributeError):
            v1.no_such_attribute  # noqa: B018
    assert [c.name for c in v1.commands] == ["MAV_CMD_COMPONENT_ARM_DISARM"]
    assert "Arm: Gyros inconsistent" in v1.statustexts and not v1.armed
    assert np.allclose(v1.true_pos, [1.0, 2.0, 0.0])
