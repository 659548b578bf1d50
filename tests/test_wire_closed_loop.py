"""Closed loop with a frame heading of -50 degrees and noisy ranges: mock vehicles fuse the
bridge's poses, one flies on them to a point given in the relative frame, and the simulated
radios range between the vehicles' true positions. The world is built here with its own
rotation (north = x cos h + y sin h, east = x sin h - y cos h, its own inverse), not the
product's; expected positions are literal."""

from __future__ import annotations

import math
import time

import numpy as np

from sitl.dwm_network import ErrorModel, SimulatedNetwork
from sitl.source import SimulatedNotifications
from sitl.vehicle import Fleet, Limits, MockVehicle, free_udp_ports
from uwb2mav.bridge import Bridge
from uwb2mav.bridge_config import BridgeConfig, VehicleLink
from uwb2mav.io.sources import DecodedSource
from uwb2mav.mavlink.mav import mavlink

HEADING_DEG = -50.0
START = np.array([[0.0, 0.0], [3.0, 0.0], [0.9, 2.7], [3.75, 3.45]])
GOAL_3 = (3.0, 2.6)
"""Where node 3 is sent, relative frame, metres."""
YAW = -0.4
GUIDED = 4
POS_ONLY = 0b110111111000
FLIGHT_ALT_M = 0.4
"""The flier's take-off altitude (the bridge reduces its slant ranges with its live height)."""


def rot() -> np.ndarray:
    h = math.radians(HEADING_DEG)
    return np.array([[math.cos(h), math.sin(h)], [math.sin(h), -math.cos(h)]])


def test_closed_loop_with_heading_flies_to_a_relative_point_and_reads_clean(paper_network) -> None:
    r = rot()
    ports = free_udp_ports(4)
    vehicles = [MockVehicle(30 + k, ports[k], "ardupilot", position_ned=(*(r @ START[k]), 0.0), yaw_rad=YAW,
                            limits=Limits(max_speed_ms=0.6, max_accel_ms2=1.0)) for k in range(4)]

    def truth(_t: float) -> np.ndarray:
        return np.array([r @ v.true_pos[:2] for v in vehicles])  # r is its own inverse

    links = tuple(VehicleLink(k, f"udpout:127.0.0.1:{v.port}", v.system_id, "ardupilot", "odometry")
                  for k, v in enumerate(vehicles))
    config = BridgeConfig(paper_network, None, "sim://", links, heading_rad=math.radians(HEADING_DEG))
    sim = SimulatedNetwork(paper_network, truth, ErrorModel(), seed=5)
    source = DecodedSource(SimulatedNotifications(sim, speed=1.0, duration_s=60.0), paper_network)
    hover_errors: list[list[float]] = []
    with Fleet(vehicles):
        bridge = Bridge(config, source).start()
        deadline = time.monotonic() + 15.0
        while not all(bridge.vehicle_links[k].latest(v.system_id, "ATTITUDE") for k, v in enumerate(vehicles)):
            assert time.monotonic() < deadline
            time.sleep(0.05)
        flier = vehicles[3]
        state = {"sent": False, "took_off": False}

        def on_frame(frame, _sol) -> None:  # noqa: ANN001
            if frame.index > 10:
                hover_errors.append([float(np.hypot(*(v.estimate[:2] - v.true_pos[:2]))) for v in vehicles[:3]])
            with flier.lock:
                # ArduPilot's order: GUIDED and arming once the EKF has a position, takeoff, then the setpoint
                if not state["took_off"] and flier.position_ok():
                    state["took_off"] = True
                    flier.handle(flier.mav.command_long_encode(flier.system_id, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                                               1, GUIDED, 0, 0, 0, 0, 0))
                    flier.handle(flier.mav.command_long_encode(flier.system_id, 1,
                                                               mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0,
                                                               0, 0, 0))
                    flier.handle(flier.mav.command_long_encode(flier.system_id, 1, mavlink.MAV_CMD_NAV_TAKEOFF, 0,
                                                               0, 0, 0, 0, 0, 0, FLIGHT_ALT_M))
                elif state["took_off"] and not state["sent"] and flier.true_pos[2] < -0.8 * FLIGHT_ALT_M:
                    state["sent"] = True
                    target = r @ np.array(GOAL_3)
                    flier.handle(flier.mav.set_position_target_local_ned_encode(
                        0, flier.system_id, 1, mavlink.MAV_FRAME_LOCAL_NED, POS_ONLY, target[0], target[1],
                        -FLIGHT_ALT_M, 0, 0, 0, 0, 0, 0, 0, 0))

        bridge.listeners.append(on_frame)

        def arrived() -> bool:
            final = r @ flier.true_pos[:2]
            return math.hypot(final[0] - GOAL_3[0], final[1] - GOAL_3[1]) < 0.1 and len(hover_errors) >= 80

        try:
            bridge.run(arrived)  # the source's 60 s is the deadline; a loaded machine only slows the loop
        finally:
            bridge.close()
    assert state["sent"] and flier.armed, "the flier never armed (external navigation unhealthy or yaw off)"
    final = r @ flier.true_pos[:2]
    assert math.hypot(final[0] - GOAL_3[0], final[1] - GOAL_3[1]) < 0.15, final
    rms = np.sqrt(np.mean(np.square(hover_errors), axis=0))
    assert rms[0] < 0.005 and rms[1] < 0.06 and rms[2] < 0.11, rms  # twice the CRLB (3.0, 5.6 cm) of nodes 1, 2
    for k, v in enumerate(vehicles):
        counts = v.ekf_checks.counts
        poses = counts["poses"]
        assert poses > 50, (k, dict(counts))
        assert counts["innovation_rejected"] <= 0.02 * poses, (k, dict(counts))
        assert counts["yaw_mismatch"] == 0 and counts["jump_without_reset"] == 0, (k, dict(counts))
        assert counts["time_not_monotonic"] == 0 and counts["heartbeat_late"] <= 1, (k, dict(counts))  # one stall
        if k < 3:  # hovering: each pose's covariance covers its true error
            assert counts["covariance_inconsistent"] <= 0.05 * poses, (k, dict(counts))
