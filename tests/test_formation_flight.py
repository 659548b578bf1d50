"""Four mock vehicles fed only by the simulated UWB network fly square -> rectangle -> square.

The mocks' EKF needs 5 s of external navigation before it has a position, as a real
ArduPilot / PX4 start does; the flight must wait for it, confirm every step, and land.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from formations.errors import FormationError
from sitl.closed_loop import build_world
from sitl.layouts import layout
from uwb2mav.bridge import Bridge
from uwb2mav.errors import ConfigError
from uwb2mav.flight import FormationFlight, load_mission
from uwb2mav.io.sources import DecodedSource
from uwb2mav.mavlink.ned import yaw_to_ned
from uwb2mav.solver.geometry import to_gauge

from .conftest import EXAMPLES


@pytest.fixture(scope="module", params=[("ardupilot", "frame"), ("px4", "frame"), ("ardupilot", "tracker")],
                ids=["ardupilot", "px4", "ardupilot-tracker"])
def flown(request: pytest.FixtureRequest) -> dict:
    """One flight per autopilot publishing frame solutions, and one publishing from the tracker."""
    from uwb2mav.network import load_network

    flavour, estimator = request.param
    net = load_network(EXAMPLES / "paper-square.toml")
    world = build_world(net, layout("square", 4), flavour, ekf_start_s=5.0)
    if flavour == "ardupilot":
        world.vehicle(1).arm_refusals = 1  # "Arm: Gyros inconsistent" once: the flight must try again
    mission = load_mission(EXAMPLES / "demo-mission.toml")
    samples: list[tuple[float, np.ndarray, np.ndarray]] = []
    with world.fleet:
        source = DecodedSource(world.simulated_notifications(seed=7, duration_s=120.0), net)
        bridge = Bridge(world.bridge_config(profile=flavour, estimator=estimator), source).start()
        flight = FormationFlight(bridge, mission).start()

        def sample() -> None:
            while not flight.done.is_set():
                samples.append((time.monotonic(), world.true_positions(),
                                np.array([world.vehicle(n).yaw for n in flight.nodes])))
                time.sleep(0.02)

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        try:
            bridge.run(flight.done.is_set)
        finally:
            bridge.close()
            sampler.join(1.0)
    vehicles = {n: world.vehicle(n) for n in flight.nodes}
    return {"flight": flight, "mission": mission, "t": np.array([t for t, _, _ in samples]), "vehicles": vehicles,
            "flavour": flavour, "estimator": estimator,
            "truth": np.array([p for _, p, _ in samples]), "yaw": np.array([y for _, _, y in samples])}


def test_every_step_confirmed_before_the_next_and_no_command_before_its_precondition(flown: dict) -> None:
    flight = flown["flight"]
    assert flight.state == "done", flight.log.events
    mode = "GUIDED" if flown["flavour"] == "ardupilot" else "OFFBOARD"
    land = "LAND" if flown["flavour"] == "ardupilot" else "AUTO_LAND"
    airborne = max(flight.log.confirmed[n]["airborne"] for n in flight.nodes)
    for node, v in flown["vehicles"].items():
        done = flight.log.confirmed[node]
        assert done[mode] < done["arm"] < done["airborne"] < done[land] < done["landed"] <= done["disarmed"]
        # the next step's command went out only after the vehicle confirmed the previous one (wall clock)
        by_name = {}
        for c in v.commands:
            by_name.setdefault(c.name, []).append(c)
        arm = [c for c in by_name["MAV_CMD_COMPONENT_ARM_DISARM"] if c.params[0] == 1.0]
        assert arm and arm[0].wall > done[mode] - 0.05 and arm[0].mode == mode
        refused = [(c.name, c.result) for c in v.commands if c.result != 0]  # 0: ACCEPTED
        if flown["flavour"] == "ardupilot" and node == 1:  # the cold IMU's refusal, retried a second later
            assert refused == [("MAV_CMD_COMPONENT_ARM_DISARM", 4)] and arm[1].result == 0
            assert arm[1].t - arm[0].t >= 0.9
            assert any("Arm: Gyros inconsistent" in e for e in flight.log.vehicle_events[1])
        else:
            assert refused == []
        first_mode = by_name["MAV_CMD_DO_SET_MODE"][0]
        assert first_mode.position_ok and first_mode.t >= 5.0  # the EKF start delay was waited for
        if flown["flavour"] == "ardupilot":
            takeoff = by_name["MAV_CMD_NAV_TAKEOFF"]
            assert len(takeoff) == 1 and takeoff[0].armed and takeoff[0].mode == "GUIDED"
            assert takeoff[0].wall > done["arm"] - 0.05
        else:
            assert first_mode.setpoint_rate_hz > 2.0  # OFFBOARD only after a setpoint stream
        assert done["airborne"] <= airborne
    moves = [p for _, p in flight.log.plans]
    assert len(moves) >= 3 and all(p.synchronisation == "phase" for p in moves[-3:])


def test_mission_ends_landed_and_disarmed_with_poses_until_the_last_disarm(flown: dict) -> None:
    for node, v in flown["vehicles"].items():
        assert not v.armed and v.true_pos[2] == 0.0 and v.landed, node
        assert v.max_pose_gap_armed_s <= 0.3, (node, v.max_pose_gap_armed_s)


def test_all_arrive_within_a_fifth_of_a_second(flown: dict) -> None:
    t, truth = flown["t"], flown["truth"]
    rel = np.array([to_gauge(p[:, :2]) for p in truth])
    for start_t, p in flown["flight"].log.plans[-3:]:
        moving = np.flatnonzero(np.linalg.norm(p.goal[:, :2] - p.start[:, :2], axis=1) > 0.5)
        if len(moving) < 2:
            continue
        arrivals = []
        for k in moving:
            dist = np.linalg.norm(rel[:, k] - p.goal[k, :2], axis=1)
            length = np.linalg.norm(p.goal[k, :2] - p.start[k, :2])
            after = (t > start_t) & (dist < 0.25 * length)  # three quarters of the way there
            arrivals.append(t[np.argmax(after)])
        assert max(arrivals) - min(arrivals) <= 0.2, arrivals


def test_separation_floor_never_broken(flown: dict) -> None:
    truth = flown["truth"][:, :, :2]
    d = np.linalg.norm(truth[:, :, None] - truth[:, None], axis=-1) + np.eye(4) * 1e9
    assert d.min() >= flown["mission"].separation_floor_m


def test_steady_state_error_at_most_five_centimetres(flown: dict) -> None:
    """Each hold's mean error over 1.0-2.8 s after arrival, from the true positions in the
    gauge frame against the plan's goal: <= 5 cm (about 1 cm is usual, frames or tracker)."""
    t, truth = flown["t"], flown["truth"]
    flight = flown["flight"]
    holds = [(when, what) for when, what in flight.log.events if what.startswith("holding ")]
    assert len(holds) == 3
    for when, _ in holds:  # the move that ended in this hold (a pause on a busy machine re-plans)
        p = [plan for start, plan in flight.log.plans if start < when][-1]
        window = (t > when + 1.0) & (t < when + 2.8)
        rel = np.array([to_gauge(q[:, :2]) for q in truth[window]])
        err = np.linalg.norm(rel - p.goal[None, :, :2], axis=-1).mean(axis=0)
        assert np.all(err <= 0.05), err
        alt = truth[window][:, :, 2].mean(axis=0)
        assert np.allclose(alt, flight.mission.altitude_m, atol=0.1)


def test_bad_plans_are_refused_before_any_setpoint(tmp_path) -> None:  # noqa: ANN001
    from uwb2mav.flight import FormationStep, Mission
    from uwb2mav.network import load_network

    net = load_network(EXAMPLES / "paper-square.toml")
    world = build_world(net, layout("square", 4))
    with world.fleet:
        source = DecodedSource(world.simulated_notifications(seed=8, duration_s=1.5), net)
        bridge = Bridge(world.bridge_config(), source).start()
        try:
            bridge.run(lambda: False)
            flight = FormationFlight(bridge, Mission((), geofence_radius_m=5.0))
            flight._on_solution(None, bridge.last_solution)
            # node 0 and node 1 fix the frame, so the square is placed from node 0's slot: 10 m sides reach 14 m
            far = FormationStep("square", {"side_m": 10.0, "centre": (20.0, 0.0), "heading_rad": 0.0}, 1.0)
            with pytest.raises(FormationError, match="outside the 5.0 m geofence"):
                flight.fly(far)
            tight = FormationStep("square", {"side_m": 0.5, "centre": (0.0, 0.0), "heading_rad": 0.0}, 1.0)
            with pytest.raises(FormationError, match="below the minimum separation"):
                flight.fly(tight)
            moving = FormationStep("moving", {"side_m": 3.0, "speed_ms": 0.5, "centre": (0.0, 0.0),
                                              "heading_rad": 0.0, "waypoints": [[0, 0], [5, 0]]}, 1.0)
            with pytest.raises(FormationError, match="fixed by static nodes"):
                flight.fly(moving)
            assert flight.log.setpoints_sent == 0
        finally:
            bridge.close()


def test_vehicles_turn_to_the_formation_yaw(flown: dict) -> None:
    # the rectangle asks for +y (NED yaw -90 degrees with the frame's heading 0), the last
    # square for +x; the first square leaves yaw alone, so the vehicles keep their 0
    t, yaw, flight = flown["t"], flown["yaw"], flown["flight"]
    holds = [when for when, what in flight.log.events if what.startswith("holding ")]
    for when, step in zip(holds, flight.mission.steps, strict=True):
        window = (t > when + 0.5) & (t < when + 2.8)
        want = 0.0 if step.yaw_rad is None else yaw_to_ned(step.yaw_rad, 0.0)
        error = np.degrees(np.abs(np.remainder(yaw[window] - want + np.pi, 2 * np.pi) - np.pi))
        assert error.max() < 2.0, (step.shape, error.max())


def test_mission_yaw_is_read_in_degrees_and_checked(tmp_path) -> None:  # noqa: ANN001
    text = (EXAMPLES / "demo-mission.toml").read_text()
    mission = load_mission(EXAMPLES / "demo-mission.toml")
    assert [s.yaw_rad for s in mission.steps] == [None, pytest.approx(np.pi / 2), 0.0]
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("yaw_deg = 90.0", 'yaw_deg = "north"'))
    with pytest.raises(ConfigError, match=r"bad\.toml.*yaw_deg.*a finite number"):
        load_mission(bad)


def test_plans_start_from_the_last_published_position_not_a_flagged_one() -> None:
    """A frame that flags a node (here its mirror image, INCONSISTENT) is not what that vehicle was
    told: the flight's positions keep the node's last published one, and its pose ages."""
    from uwb2mav.network import load_network
    from uwb2mav.solver.flags import NodeFlag
    from uwb2mav.solver.localization import Solution

    net = load_network(EXAMPLES / "paper-square.toml")
    world = build_world(net, layout("square", 4))
    source = DecodedSource(world.simulated_notifications(seed=1, duration_s=1.0), net)
    bridge = Bridge(world.bridge_config(), source)
    try:
        flight = FormationFlight(bridge, load_mission(EXAMPLES / "demo-mission.toml"))
        truth = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0], [3.0, 3.0]])

        def solution(positions: np.ndarray, flags: list[int]) -> Solution:
            return Solution(positions, np.tile(np.eye(2) * 1e-3, (4, 1, 1)), np.array(flags), 0.02, (), np.zeros(0))

        for listener in bridge.listeners:
            listener(None, solution(truth, [0, 0, 0, 0]))
        assert np.allclose(flight.published_xy(), truth)
        time.sleep(0.05)
        mirrored = truth * [1.0, -1.0]
        for listener in bridge.listeners:
            listener(None, solution(mirrored, [0, 0, int(NodeFlag.INCONSISTENT), 0]))
        xy = flight.current_positions()[:, :2]
        expected = truth.copy()
        expected[[0, 1, 3]] = mirrored[[0, 1, 3]]
        np.testing.assert_allclose(xy[[flight.nodes.index(k) for k in range(4)]], expected)
        assert flight.pose_age(2) >= 0.05 > flight.pose_age(3)
    finally:
        bridge.close()
