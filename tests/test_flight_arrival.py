"""Every move is confirmed before its hold: a vehicle slower than its plan (a weak vehicle, a
headwind: ``sitl.vehicle.Limits.max_speed_ms``, the fastest it can fly) holds back the hold and
the next formation until it is in its slot; one that never gets there ends the mission by
``on_arrival_timeout``. Mock autopilots in their own process, on loopback UDP."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from sitl.closed_loop import World, build_world
from sitl.layouts import layout
from sitl.vehicle import Faults, Limits
from uwb2mav.errors import ConfigError, MissionError
from uwb2mav.flight import FormationFlight, load_mission
from uwb2mav.network import load_network
from uwb2mav.solver.geometry import to_gauge

from .conftest import EXAMPLES
from .test_flight_safety import HEADER, _fly, _mission

RECTANGLE = '[[formations]]\nshape = "rectangle"\nlength_m = 4.5\nwidth_m = 3.0\ncentre = [2.25, 1.5]\nhold_s = 1.0\n'
SQUARE = '[[formations]]\nshape = "square"\nside_m = 3.0\ncentre = [1.5, 1.5]\nhold_s = 1.0\n'
SLOW = 3
"""Node 3 starts at (3, 3); the rectangle's slot for it is (4.5, 3), 1.5 m away."""
SLOT = np.array([4.5, 3.0])


def _world(max_speed_ms: float) -> World:
    world = build_world(load_network(EXAMPLES / "paper-square.toml"), layout("square", 4), "ardupilot",
                        ekf_start_s=1.0, process=True)
    world.vehicle(SLOW).update(limits=Limits(max_speed_ms=max_speed_ms))
    return world


def _sampler(world: World, samples: list[tuple[float, np.ndarray]]):  # noqa: ANN202
    def sample(flight: FormationFlight) -> None:
        while not flight.done.is_set():
            samples.append((time.monotonic(), to_gauge(world.true_positions()[:, :2])))
            time.sleep(0.02)
    return sample


def _events(flight: FormationFlight, start: str) -> list[float]:
    return [when for when, what in flight.log.events if what.startswith(start)]


def test_a_lagging_vehicle_holds_back_the_hold_and_the_next_formation(tmp_path: Path) -> None:
    """The slow vehicle needs about 6 s for a 1.5 m move planned in under 3 s; while the flight
    waits for it, another vehicle's link is cut for 2.5 s: the wait pauses as a hold does."""
    world = _world(max_speed_ms=0.25)
    mission = load_mission(_mission(tmp_path, RECTANGLE + SQUARE, head=HEADER + "arrival_timeout_s = 30.0\n"))
    samples: list[tuple[float, np.ndarray]] = []
    sample = _sampler(world, samples)
    cut: dict[str, float] = {}

    def during(flight: FormationFlight) -> None:
        threading.Thread(target=sample, args=(flight,), daemon=True).start()
        while not flight.log.plans or not _events(flight, "moving to rectangle"):
            if flight.done.is_set():
                return
            time.sleep(0.02)
        start, p = flight.log.plans[-1]
        time.sleep(max(0.0, start + p.duration_s + 0.5 - time.monotonic()))
        if not _events(flight, "arrived at rectangle"):
            t = world.vehicle(2).t
            world.vehicle(2).update(faults=Faults(down_from_s=t, down_until_s=t + 2.5))
            cut["at"] = time.monotonic()

    with world.fleet:
        flight = _fly(world, mission, during=during)
    assert flight.state == "done", flight.log.events[-10:]
    events = [what for _, what in flight.log.events]
    t = np.array([when for when, _ in samples])
    slow = np.array([xy[SLOW] for _, xy in samples])
    first_start, first = flight.log.plans[0]
    assert np.linalg.norm(first.goal[flight.nodes.index(SLOW), :2] - SLOT) < 0.05
    plan_end = first_start + first.duration_s
    behind = np.linalg.norm(slow[np.argmax(t >= plan_end)] - SLOT)
    assert behind > 0.5, behind  # it really lagged: the plan was over, the vehicle far from its slot

    # the wait paused when vehicle 2's link went, and resumed
    assert "at" in cut, events
    pause = [w for w, what in flight.log.events if what.startswith("vehicle 2: ") and "every vehicle holds" in what]
    assert pause and cut["at"] <= pause[0] <= cut["at"] + 2.5, (cut, pause)
    assert "every vehicle back: resuming" in events

    hold = _events(flight, "holding rectangle")
    assert len(hold) == 1 and hold[0] > pause[0]
    arrived = np.linalg.norm(slow - SLOT, axis=1) <= mission.arrival_tolerance_m + 0.1
    first_there = t[np.argmax(arrived)]
    assert arrived.any() and hold[0] >= first_there + mission.arrival_settle_s - 0.1, (hold[0], first_there)
    assert np.linalg.norm(slow[np.argmin(abs(t - hold[0]))] - SLOT) <= mission.arrival_tolerance_m + 0.1
    square = _events(flight, "moving to square")
    assert square and square[0] >= hold[0] + 1.0  # the next formation after the whole hold

    rectangle = [a for _, a in flight.log.arrivals if a.what == "rectangle"]
    assert rectangle[-1].arrived and rectangle[-1].wait_s >= mission.arrival_settle_s
    assert rectangle[-1].horizontal_m <= mission.arrival_tolerance_m
    assert any(line.startswith("arrival: arrived at rectangle") for line in flight.report())
    for n in flight.nodes:
        assert not world.vehicle(n).armed and world.vehicle(n).true_pos[2] == 0.0


@pytest.mark.parametrize("policy", ["land", "continue"])
def test_a_vehicle_that_never_arrives_meets_on_arrival_timeout(tmp_path: Path, policy: str,
                                                               caplog: pytest.LogCaptureFixture) -> None:
    """At 2 cm/s the slow vehicle needs over a minute for its 1.5 m: after arrival_timeout_s the
    mission lands everyone ("land") or flies on with a warning naming it ("continue")."""
    world = _world(max_speed_ms=0.02)
    head = HEADER + f'arrival_timeout_s = 3.0\non_arrival_timeout = "{policy}"\n'
    mission = load_mission(_mission(tmp_path, RECTANGLE, head=head))
    with world.fleet, caplog.at_level(logging.WARNING, logger="uwb2mav.flight"):
        flight = _fly(world, mission)
    events = [what for _, what in flight.log.events]
    start, p = flight.log.plans[0]
    (when, arrival), = flight.log.arrivals
    assert not arrival.arrived and arrival.what == "rectangle" and arrival.node == SLOW
    assert arrival.horizontal_m > 1.0  # it barely moved
    assert when - (start + p.duration_s) >= mission.arrival_timeout_s
    report = "\n".join(flight.report())
    assert "arrival: not arrived at rectangle" in report and "vehicle 3 worst" in report
    landing = _events(flight, "landing 4 vehicles")
    if policy == "land":
        assert flight.state == "failed" and isinstance(flight.error, MissionError), events[-5:]
        assert flight.error.node == SLOW and "not arrived at rectangle" in str(flight.error)
        assert "on_arrival_timeout = 'land'" in str(flight.error)
        assert not _events(flight, "holding ") and landing and landing[0] >= when
    else:
        assert flight.state == "done", events[-5:]
        warned = [w for w, what in flight.log.events if "on_arrival_timeout = 'continue'" in what]
        assert warned and any("on_arrival_timeout = 'continue'" in e for e in flight.log.vehicle_events[SLOW])
        logged = [r for r in caplog.records if r.levelno == logging.WARNING and "not arrived at rectangle" in
                  r.getMessage()]
        assert logged and "vehicle 3 worst" in logged[0].getMessage()
        hold = _events(flight, "holding rectangle")
        assert hold and hold[0] >= warned[0] and landing[0] >= hold[0] + 1.0
    for n in flight.nodes:
        assert not world.vehicle(n).armed and world.vehicle(n).true_pos[2] == 0.0


def test_arrival_keys_are_read_and_checked(tmp_path: Path) -> None:
    body = SQUARE
    default = load_mission(_mission(tmp_path, body))
    assert (default.arrival_tolerance_m, default.arrival_settle_s, default.arrival_timeout_s,
            default.on_arrival_timeout) == (0.25, 0.5, 15.0, "land")
    set_ = load_mission(_mission(tmp_path, body, head=HEADER + 'arrival_tolerance_m = 0.3\narrival_settle_s = 1.0\n'
                                 'arrival_timeout_s = 40.0\non_arrival_timeout = "continue"\n'))
    assert (set_.arrival_tolerance_m, set_.arrival_settle_s, set_.arrival_timeout_s,
            set_.on_arrival_timeout) == (0.3, 1.0, 40.0, "continue")
    small = load_mission(_mission(tmp_path, body, head=HEADER.replace("0.8", "0.5")))
    assert small.arrival_tolerance_m == pytest.approx(0.2)  # 0.4 x the floor when that is below 0.25
    for line, match in (("arrival_tolerance_m = 0.5", r"arrival_tolerance_m.*below half of separation_floor_m"),
                        ("arrival_tolerance_m = 0.01", r"arrival_tolerance_m.*\[0.05, 2.0\]"),
                        ("arrival_timeout_s = 0.0", r"arrival_timeout_s.*\[1.0, 600.0\]"),
                        ("arrival_settle_s = -1.0", r"arrival_settle_s"),
                        ('on_arrival_timeout = "hover"', r"on_arrival_timeout.*land, continue")):
        with pytest.raises(ConfigError, match=r"bad\.toml.*" + match):
            load_mission(_mission(tmp_path, body, "bad.toml", HEADER + line + "\n"))
