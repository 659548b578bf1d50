"""Where the mock ArduPilot lands: from GUIDED in the air at its position target, as
``ModeLand::init`` keeps an active horizontal controller (ArduCopter/mode_land.cpp), not at
the pose of that instant. Real UDP to one mock vehicle."""

from __future__ import annotations

import numpy as np
import pytest

from sitl.vehicle import COPTER_MODES
from uwb2mav.mavlink.mav import mavlink

from .test_vehicle import POS_ONLY, Harness


def test_ardupilot_land_from_guided_lands_at_the_position_target_not_at_one_noisy_pose() -> None:
    h = Harness("ardupilot", ekf_start_s=0.5)
    try:
        h.run(1.0, lambda t: h.odometry())
        h.command(mavlink.MAV_CMD_DO_SET_MODE, 1, COPTER_MODES["GUIDED"])
        h.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        h.run(0.2, lambda t: h.odometry(*h.v.true_pos[:2]))
        h.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.0)
        h.run(4.0, lambda t: h.odometry(*h.v.true_pos[:2]))
        h.run(4.0, lambda t: (h.odometry(*h.v.true_pos[:2]), h.setpoint(1.0, 0.5, -2.0, POS_ONLY)))
        assert h.v.true_pos == pytest.approx([1.0, 0.5, -2.0], abs=0.05)
        x, y = h.v.true_pos[:2]
        h.odometry(x + 0.15, y)  # one pose 15 cm off (UWB noise), fused just before LAND
        h.run(0.02)
        assert h.v.estimate[0] == pytest.approx(x + 0.15, abs=0.01)
        h.command(mavlink.MAV_CMD_DO_SET_MODE, 1, COPTER_MODES["LAND"])
        h.run(6.0, lambda t: h.odometry(*h.v.true_pos[:2]))
        assert h.v.mode_name == "LAND" and h.v.true_pos[2] == 0.0 and not h.v.armed
        np.testing.assert_allclose(h.v.true_pos[:2], [1.0, 0.5], atol=0.02)
    finally:
        h.close()
