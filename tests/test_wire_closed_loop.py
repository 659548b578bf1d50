"""Closed loop with a frame heading of -50 degrees and noisy ranges: mock vehicles fuse the
bridge's poses, one flies on them to a point given in the relative frame, holds there, climbs
at 1 m/s and holds again, while the simulated radios range between the vehicles' true 3-D
positions (ground modules at 0 m, the flier at its true height) and the bridge reduces the
slant ranges with the flier's LOCAL_POSITION_NED. The world is built here with its own
rotation (north = x cos h + y sin h, east = x sin h - y cos h, its own inverse), not the
product's; expected positions are literal."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from sitl.dwm_network import ErrorModel, SimulatedNetwork
from sitl.fleet_process import ProcessFleet, VehicleSpec
from sitl.source import SimulatedNotifications
from sitl.vehicle import Limits, free_udp_ports
from uwb2mav.bridge import Bridge
from uwb2mav.bridge_config import BridgeConfig, VehicleLink
from uwb2mav.io.sources import DecodedSource
from uwb2mav.mavlink.mav import mavlink

from .test_heights import horizontal_bound

HEADING_DEG = -50.0
START = np.array([[0.0, 0.0], [3.0, 0.0], [0.9, 2.7], [3.75, 3.45]])
GOAL_3 = (3.0, 2.6)
"""Where node 3 is sent, relative frame, metres. It ranges to nodes 0 and 1 only (same_side)."""
YAW = -0.4
GUIDED = 4
POS_ONLY = 0b110111111000
POS_VEL = 0b110111000000
FLIGHT_ALT_M = 1.0
"""The flier's take-off altitude, metres above the ground modules."""
CLIMB_MS = 1.0
BRAKE_MS2 = 0.5
SETTLE_S, HOLD_S = 1.0, 2.8
"""At each hold the steady-state error is the mean over SETTLE_S..HOLD_S after arrival (the
formation tests' window)."""
STEADY_M = 0.10
"""The formation tests' steady-state bound."""
FLIER_HEIGHT_SIGMA_M = 0.01
"""The flier's live-height standard deviation given to the bridge: the mock's LOCAL_POSITION_NED
carries its true height (a perfect barometer); what is left is the time between it and the ranges."""


def rot() -> np.ndarray:
    h = math.radians(HEADING_DEG)
    return np.array([[math.cos(h), math.sin(h)], [math.sin(h), -math.cos(h)]])


def fly(network, levels: tuple[float, ...]) -> dict:  # noqa: ANN001
    """Take off to ``levels[0]`` m, fly node 3 to GOAL_3 and hold; then climb at CLIMB_MS to each
    next level and hold. Returns per-frame samples and the vehicles. The autopilots run in a
    child process (their own processor): a loaded machine does not freeze them."""
    r = rot()
    ports = free_udp_ports(4)
    fleet = ProcessFleet([VehicleSpec(30 + k, ports[k], "ardupilot", position_ned=(*(r @ START[k]), 0.0), yaw_rad=YAW,
                                      limits=Limits(max_speed_ms=0.6, max_accel_ms2=1.0)) for k in range(4)])
    vehicles = fleet.vehicles
    encoder = mavlink.MAVLink(None, 255, 190)

    def truth(t: float) -> np.ndarray:  # r is its own inverse; z up, the ground modules' antennas at 0 m
        # at the range's time (t > 0; else now): each vehicle's last step carried along its velocity
        at = notes._start + t if t > 0 else time.monotonic()
        out = []
        for v in vehicles:
            _, stepped, pos, vel = v.kinematics()
            ned = pos + vel * min(max(at - stepped, -0.5), 0.5)
            out.append([*(r @ ned[:2]), -ned[2]])
        return np.array(out)

    links = tuple(VehicleLink(k, f"udpout:127.0.0.1:{v.port}", v.system_id, "ardupilot", "odometry",
                              height_sigma_m=FLIER_HEIGHT_SIGMA_M if k == 3 else 0.1)
                  for k, v in enumerate(vehicles))
    config = BridgeConfig(network, None, "sim://", links, heading_rad=math.radians(HEADING_DEG))
    height_sigmas = [*network.height_sigmas()[:3], FLIER_HEIGHT_SIGMA_M]
    sim = SimulatedNetwork(network, truth, ErrorModel(), seed=5)
    notes = SimulatedNotifications(sim, speed=1.0, duration_s=90.0)
    source = DecodedSource(notes, network)
    hover_errors: list[list[float]] = []
    samples: list[tuple] = []
    holds: list[tuple[float, float]] = []
    """(level, range-clock time of arrival)"""
    flier = vehicles[3]
    state = {"phase": "ground", "level": 0, "t0": 0.0, "z": 0.0}

    def setpoint(xy: np.ndarray, up: float, climb: float) -> None:
        flier.call("handle", encoder.set_position_target_local_ned_encode(
            0, flier.system_id, 1, mavlink.MAV_FRAME_LOCAL_NED, POS_VEL if climb else POS_ONLY, xy[0], xy[1], -up,
            0, 0, -climb, 0, 0, 0, 0, 0))

    with fleet:
        bridge = Bridge(config, source).start()
        deadline = time.monotonic() + 15.0
        while not all(bridge.vehicle_links[k].latest(v.system_id, "ATTITUDE") for k, v in enumerate(vehicles)):
            assert time.monotonic() < deadline
            time.sleep(0.05)

        def on_frame(frame, sol) -> None:  # noqa: ANN001
            if frame.index > 10:
                hover_errors.append([float(np.hypot(*(v.estimate[:2] - v.true_pos[:2]))) for v in vehicles[:3]])
            xyz = truth(0.0)  # now
            used = bridge.node_heights()[0][3]  # the flier's height the bridge reduces with, at the same moment
            lpn = bridge.vehicle_links[3].latest(flier.system_id, "LOCAL_POSITION_NED")
            lpn_age = time.time() - lpn._timestamp if lpn is not None else math.inf
            lag = time.monotonic() - flier.kinematics()[1]  # since the fleet's last step
            target = r @ np.array(GOAL_3)
            phase, up = state["phase"], -flier.true_pos[2]
            # ArduPilot's order: GUIDED and arming once the EKF has a position, takeoff, then the setpoint
            if phase == "ground" and flier.call("position_ok"):
                state["phase"] = "takeoff"
                for command, params in ((mavlink.MAV_CMD_DO_SET_MODE, (1, GUIDED, 0, 0, 0, 0, 0)),
                                        (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1, 0, 0, 0, 0, 0, 0)),
                                        (mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, levels[0]))):
                    flier.call("handle", encoder.command_long_encode(flier.system_id, 1, command, 0, *params))
            elif phase == "takeoff" and up > 0.8 * levels[0]:
                state["phase"] = "fly"
                setpoint(target, levels[0], 0.0)
            elif phase == "fly" and math.dist(xyz[3, :2], GOAL_3) < 0.1:
                state["phase"] = "hold"
                holds.append((levels[0], frame.t))
            elif phase == "hold" and frame.t - holds[-1][1] > HOLD_S and state["level"] + 1 < len(levels):
                state.update(phase="climb", level=state["level"] + 1, t0=frame.t, z=levels[state["level"]])
            elif phase == "climb":  # 1 m/s, slowing at BRAKE_MS2 into the next level
                top = levels[state["level"]]
                speed = min(CLIMB_MS, math.sqrt(2 * BRAKE_MS2 * max(top - state["z"], 0.0)))
                state["z"] = min(top, state["z"] + speed * (frame.t - state["t0"]))
                state["t0"] = frame.t
                if state["z"] >= top - 1e-3:
                    state["phase"] = "level"
                    setpoint(target, top, 0.0)
                else:
                    setpoint(target, state["z"], speed)
            elif phase == "level" and abs(up - levels[state["level"]]) < 0.05:
                state["phase"] = "hold"
                holds.append((levels[state["level"]], frame.t))
            if state["phase"] in ("hold", "climb", "level"):
                bound = horizontal_bound(xyz, network, config.sigma_m, height_sigmas)[3]
                samples.append((frame.t, state["phase"], xyz[3].copy(), sol.positions[3].copy(), int(sol.flags[3]),
                                bound, used, lpn_age, lag))

        bridge.listeners.append(on_frame)

        def done() -> bool:
            return (len(holds) == len(levels) and frame_t(samples) - holds[-1][1] > HOLD_S
                    and len(hover_errors) >= 80)

        try:
            bridge.run(done)  # the source's 90 s is the deadline; a loaded machine only slows the loop
        finally:
            bridge.close()
    return {"vehicles": vehicles, "holds": holds, "samples": samples, "hover_errors": hover_errors}


def frame_t(samples: list[tuple]) -> float:
    return samples[-1][0] if samples else -math.inf


def check(flown: dict, levels: tuple[float, ...]) -> None:
    vehicles, holds, samples = flown["vehicles"], flown["holds"], flown["samples"]
    flier = vehicles[3]
    assert flier.armed, "the flier never armed (external navigation unhealthy or yaw off)"
    assert [level for level, _ in holds] == list(levels), holds
    t = np.array([s[0] for s in samples])
    xyz = np.array([s[2] for s in samples])
    pos = np.array([s[3] for s in samples])
    flags = np.array([s[4] for s in samples])
    bound = np.array([s[5] for s in samples])
    used = np.array([s[6] for s in samples])
    # the bridge reduced with the flier's height from its LOCAL_POSITION_NED (climbing: up to a
    # telemetry period and a frame behind). Judged where the telemetry was fresh (1.5 periods of
    # the 10 Hz stream) and the fleet's process was stepping: a loaded machine that starves it
    # stops its vehicles and their reports while the truth here runs on along their velocity
    fresh = (np.array([s[7] for s in samples]) < 0.15) & (np.array([s[8] for s in samples]) < 0.1)
    assert fresh.mean() > 0.7, fresh.mean()
    assert np.abs(used - xyz[:, 2])[fresh].max() < 0.25, np.abs(used - xyz[:, 2])[fresh].max()
    for level, arrived in holds:
        window = (t > arrived + SETTLE_S) & (t < arrived + HOLD_S)
        assert window.sum() >= 10, (level, window.sum())
        assert abs(xyz[window, 2].mean() - level) < 0.1, (level, xyz[window, 2].mean())  # as the formation tests
        steady = np.linalg.norm(xyz[window, :2] - np.array(GOAL_3), axis=1).mean()
        assert steady <= STEADY_M, (level, steady)
    good = flags == 0
    assert good.mean() > 0.95, good.mean()
    err = np.linalg.norm(pos - xyz[:, :2], axis=1)
    gross = good & (err > np.maximum(0.3, 6 * bound))
    assert not gross.any(), err[gross]
    climbing = np.array([s[1] == "climb" for s in samples])
    if len(levels) > 1:
        assert climbing.sum() >= 10 and np.ptp(xyz[climbing, 2]) > 0.8 * (levels[-1] - levels[0]) - 0.5
    ratio = math.sqrt(np.sum(err[good] ** 2) / np.sum(bound[good] ** 2))
    print(f"flier at {levels} m: horizontal RMSE/CRLB {ratio:.3f} over {good.sum()} frames "
          f"({(good & climbing).sum()} climbing)")
    assert ratio <= 1.1
    rms = np.sqrt(np.mean(np.square(flown["hover_errors"]), axis=0))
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


def test_closed_loop_with_heading_flies_to_a_relative_point_at_1_m_and_climbs_to_5_m(paper_network) -> None:
    levels = (FLIGHT_ALT_M, 5.0)
    check(fly(paper_network, levels), levels)


@pytest.mark.soak
def test_closed_loop_holds_its_setpoint_at_every_metre_up_to_5_m(paper_network) -> None:
    levels = (FLIGHT_ALT_M, 2.0, 3.0, 4.0, 5.0)
    check(fly(paper_network, levels), levels)


def test_paper_network_ground_modules_stand_at_0_m(paper_network) -> None:
    """The world above puts nodes 0-2 at 0 m and the flier's antenna at its altitude: the bridge
    must agree (no height_m in the file, the take-off height defaults to the node's)."""
    assert paper_network.heights() == [0.0] * 4
    assert VehicleLink(3, "udpout:127.0.0.1:1", 4, "ardupilot", "odometry").takeoff_height_m is None
