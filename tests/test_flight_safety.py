"""Flights that must end on the ground: unflyable missions refused before any command, a
vehicle rebooted mid-mission, SIGTERM mid-flight, one vehicle with ground nodes fixing the
frame, and vehicles that stream nothing until asked. Mock autopilots on loopback UDP."""

from __future__ import annotations

import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from sitl.closed_loop import build_world
from sitl.layouts import layout
from sitl.vehicle import Faults
from uwb2mav.bridge import Bridge
from uwb2mav.errors import ConfigError, MissionError, MissionPlanError
from uwb2mav.flight import FormationFlight, load_mission
from uwb2mav.io.sources import DecodedSource
from uwb2mav.network import load_network, load_network_dict

from .conftest import EXAMPLES, ROOT, uwb2mav_cmd

SUMMARY_ROW = r"^\s+(\d)\s+[\d.]+\s+[\d.]+\s+\d+\s+\d+\s+[\d.]+\s+(yes|no)\s+(-?[\d.]+)\s+([\d.]+)$"
"""The demo's per-node summary: node, ..., armed, true altitude (m), longest pose gap while armed (s)."""
HEADER = 'format = "uwb2mav-mission"\nversion = 1\naltitude_m = 2.0\nseparation_floor_m = 0.8\n'


def _mission(tmp_path: Path, body: str, name: str = "m.toml", head: str = HEADER) -> Path:
    path = tmp_path / name
    path.write_text(head + body)
    return path


def _fly(world, mission, seconds: float = 120.0, seed: int = 5, during=None) -> FormationFlight:  # noqa: ANN001
    net = world.network
    source = DecodedSource(world.simulated_notifications(seed=seed, duration_s=seconds), net)
    bridge = Bridge(world.bridge_config(profile=world.fleet.vehicles[0].flavour), source).start()
    flight = FormationFlight(bridge, mission).start()
    if during is not None:
        threading.Thread(target=during, args=(flight,), daemon=True).start()
    try:
        bridge.run(flight.done.is_set)
    finally:
        flight.stop()
        bridge.close()
    return flight


# --- refused before the first command -----------------------------------------------------
BAD = {
    "separation": 'geofence_radius_m = 20.0\n[[formations]]\nshape = "square"\nside_m = 0.5\ncentre = [0.25, 0.25]\n',
    "geofence": 'geofence_radius_m = 5.0\n[[formations]]\nshape = "square"\nside_m = 10.0\ncentre = [5.0, 5.0]\n',
    "second step": ('[[formations]]\nshape = "square"\nside_m = 3.0\ncentre = [1.5, 1.5]\n'
                    '[[formations]]\nshape = "line"\nspacing_m = 0.3\n'),
    "moving with frame vehicles": ('[[formations]]\nshape = "moving"\nside_m = 3.0\nspeed_ms = 0.3\n'
                                   'waypoints = [[0.0, 0.0], [3.0, 0.0]]\n'),
}


def test_unflyable_missions_are_refused_before_any_command(tmp_path: Path) -> None:
    net = load_network(EXAMPLES / "paper-square.toml")
    world = build_world(net, layout("square", 4), ekf_start_s=0.5, process=True)
    with world.fleet:
        for name, body in BAD.items():
            mission = load_mission(_mission(tmp_path, body, f"{name.replace(' ', '_')}.toml"))
            flight = _fly(world, mission, seconds=3.0)
            assert flight.state == "failed" and isinstance(flight.error, MissionPlanError), (name, flight.error)
            assert "formation" in str(flight.error), flight.error
            for v in world.fleet.vehicles:
                sent = [c.name for c in v.commands if c.name != "MAV_CMD_SET_MESSAGE_INTERVAL"]
                assert sent == [] and v.counters.received.get("SET_POSITION_TARGET_LOCAL_NED", 0) == 0, name


def test_mission_files_that_cannot_be_read_are_refused_at_load(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"nan\.toml.*centre.*finite"):
        load_mission(_mission(tmp_path, '[[formations]]\nshape = "square"\nside_m = 3.0\ncentre = [nan, 0.0]\n',
                              "nan.toml"))
    with pytest.raises(ConfigError, match=r"file.*not found"):
        load_mission(_mission(tmp_path, '[[formations]]\nshape = "file"\nfile = "missing.toml"\n', "file.toml"))
    with pytest.raises(ConfigError, match="on_vehicle_loss"):
        load_mission(_mission(tmp_path, 'on_vehicle_loss = "pray"\n[[formations]]\nshape = "line"\nspacing_m = 1.0\n',
                              "loss.toml"))


def test_demo_check_exits_zero_for_the_demo_mission_and_three_for_an_unflyable_one(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    good = subprocess.run(uwb2mav_cmd("demo", "--check", "--quiet", "--ekf-start", "0.5"), capture_output=True,
                          text=True, timeout=60, env=env)
    assert good.returncode == 0, good.stderr[-2000:]
    assert "mission checked" in good.stdout
    bad = _mission(tmp_path, BAD["geofence"])
    out = subprocess.run(uwb2mav_cmd("demo", "--check", "--quiet", "--mission", str(bad)), capture_output=True,
                         text=True, timeout=60, env=env)
    assert out.returncode == 3, out.stderr[-2000:]
    assert "geofence" in out.stderr


# --- one vehicle, ground nodes fix the frame ---------------------------------------------------
def _one_vehicle_network():  # noqa: ANN202
    nodes = []
    for k in range(4):
        node = {"id": k, "devices": [{"role": "anchor", "uwb_address": f"0x{0x2000 + k:04x}"},
                                     {"role": "tag", "uwb_address": f"0x{0x3000 + k:04x}",
                                      "ble_address": f"D1:00:00:00:00:{k:02X}"}]}
        if k == 3:
            node["mavlink_system_id"] = 4
        nodes.append(node)
    return load_network_dict({"format": "uwb2mav-network", "version": 1, "name": "three on the ground", "nodes": nodes})


def test_one_vehicle_with_ground_nodes_takes_off_moves_and_lands(tmp_path: Path) -> None:
    net = _one_vehicle_network()
    world = build_world(net, layout("square", 4), "ardupilot", ekf_start_s=2.0, process=True)
    square = load_mission(_mission(tmp_path, '[[formations]]\nshape = "square"\nside_m = 3.0\n', "sq.toml"))
    # 0.5 m up: the 2-D solve reads the slant ranges to the ground nodes as horizontal (a few cm here)
    mission = load_mission(_mission(tmp_path, '[[formations]]\nshape = "line"\nspacing_m = 1.0\n'
                                    'centre = [2.0, 1.5]\nhold_s = 2.0\n', "one.toml",
                                    HEADER.replace("altitude_m = 2.0",
                                                   'altitude_m = 0.5\nend = "hold"\nend_hold_s = 1.0')))
    held: list[np.ndarray] = []

    def watch(flight: FormationFlight) -> None:
        while not flight.done.is_set():
            if flight.state.startswith("formation") and any(w.startswith("holding ") for _, w in flight.log.events):
                held.append(world.true_positions()[3].copy())
            time.sleep(0.05)

    with world.fleet:
        refused = _fly(world, square, seconds=3.0)
        assert isinstance(refused.error, MissionPlanError) and "at least 4 vehicles" in str(refused.error)
        assert [c for c in world.vehicle(3).commands if c.name != "MAV_CMD_SET_MESSAGE_INTERVAL"] == []
        flight = _fly(world, mission, during=watch)
    v = world.vehicle(3)
    assert flight.state == "done", flight.log.events
    events = [w for _, w in flight.log.events]
    assert events.index("end: holding for 1.0 s") < events.index("landing 1 vehicles (mission complete)")
    assert len(held) > 10
    err = np.linalg.norm(np.array(held)[:, :2] - [2.0, 1.5], axis=1)
    assert err[len(err) // 2:].max() < 0.2  # true position against the goal, second half of the hold
    assert np.allclose(np.array(held)[:, 2], 0.5, atol=0.15)
    assert not v.armed and v.true_pos[2] == 0.0 and v.max_pose_gap_armed_s <= 0.3


# --- a vehicle reboots in flight ------------------------------------------------------------
@pytest.mark.parametrize("policy", ["land", "resume"])
def test_vehicle_rebooted_mid_mission(tmp_path: Path, policy: str) -> None:
    net = load_network(EXAMPLES / "paper-square.toml")
    world = build_world(net, layout("square", 4), "ardupilot", ekf_start_s=1.0, process=True)
    text = (EXAMPLES / "demo-mission.toml").read_text().replace('on_vehicle_loss = "land"',
                                                                f'on_vehicle_loss = "{policy}"')
    assert f'on_vehicle_loss = "{policy}"' in text
    mission = load_mission(_mission(tmp_path, "", head=text))
    rebooted: dict[str, float] = {}

    def reboot(flight: FormationFlight) -> None:
        while not any(w.startswith("holding square") for _, w in flight.log.events):
            if flight.done.is_set():
                return
            time.sleep(0.02)
        rebooted["at"] = time.monotonic()
        world.vehicle(2).reboot()

    with world.fleet:
        flight = _fly(world, mission, during=reboot)
    assert "at" in rebooted
    held = flight.streamer.holding_since
    pause = [when for when, what in flight.log.events if "rebooted: every vehicle holds" in what]
    assert pause and flight.log.pauses >= 1
    assert flight.state != "done" or policy == "resume"
    if policy == "land":
        assert flight.state == "failed" and isinstance(flight.error, MissionError)
        assert flight.error.node == 2 and "rebooted" in str(flight.error)
    else:
        restart = [when for when, what in flight.log.events if "running its start again" in what]
        assert restart and flight.log.confirmed[2]["airborne"] > rebooted["at"]
        assert flight.state == "done", flight.log.events[-10:]
    for n in flight.nodes:
        v = world.vehicle(n)
        assert not v.armed and v.true_pos[2] == 0.0, n
        if n != 2:  # the 0.3 s bound is the SIGTERM tests' subject; here a falling node may cost frames
            assert v.max_pose_gap_armed_s <= 1.0
    hold_times = [when for when, what in flight.log.events if what.startswith("vehicle 2: rebooted")]
    assert hold_times and hold_times[0] - rebooted["at"] <= 0.5
    assert held is None or held - rebooted["at"] <= 0.5


# --- SIGTERM at a random time in flight ------------------------------------------------------
def _demo_in_flight(flavour: str, seed: int) -> tuple[subprocess.Popen, threading.Event, list[str]]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "uwb2mav.cli", "-v", "demo", "--quiet", "--flavour", flavour, "--ekf-start", "1.0",
           "--seed", str(seed)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    airborne = threading.Event()
    err_lines: list[str] = []

    def read_err() -> None:
        assert proc.stderr is not None
        try:
            for line in proc.stderr:
                err_lines.append(line)
                if "airborne at" in line:
                    airborne.set()
        except ValueError:
            pass  # closed

    threading.Thread(target=read_err, daemon=True).start()
    return proc, airborne, err_lines


def test_a_second_signal_exits_at_once() -> None:
    proc, airborne, err_lines = _demo_in_flight("ardupilot", 9)
    try:
        assert airborne.wait(60), "".join(err_lines[-20:])
        proc.send_signal(signal.SIGTERM)
        # the second signal only once the first was handled: two that arrive before Python runs its
        # handler are one call of it
        deadline = time.monotonic() + 60
        while not any("landing every vehicle (again to exit at once)" in line for line in err_lines):
            assert time.monotonic() < deadline and proc.poll() is None, "".join(err_lines[-20:])
            time.sleep(0.02)
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
        out = proc.stdout.read() if proc.stdout else ""
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 4
    assert any("again: exiting now" in line for line in err_lines)
    rows = re.findall(SUMMARY_ROW, out, re.M)
    assert len(rows) == 4 and any(armed == "yes" and float(alt) > 0.5 for _, armed, alt, _ in rows), out
    # (the mocks live in the demo process: exiting at once leaves them in the air, unlanded)


def _sigterm_run(flavour: str, seed: int) -> None:
    proc, airborne, err_lines = _demo_in_flight(flavour, seed)
    try:
        assert airborne.wait(60), "".join(err_lines[-20:])
        time.sleep(random.Random(seed).uniform(0.0, 10.0))  # the formations fly for about 17 s after take-off
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=90)
        out = proc.stdout.read() if proc.stdout else ""
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 4, out[-2000:] + "".join(err_lines[-20:])
    rows = re.findall(SUMMARY_ROW, out, re.M)
    assert len(rows) == 4, out
    for node, armed, alt, gap in rows:
        assert armed == "no" and abs(float(alt)) < 0.05, (node, armed, alt)
        assert float(gap) <= 0.3, (node, gap)
    assert "SIGTERM received" in out or "SIGTERM" in "".join(err_lines)


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_sigterm_in_flight_lands_everyone_with_poses_until_disarmed(flavour: str) -> None:
    _sigterm_run(flavour, 1)


@pytest.mark.soak
@pytest.mark.parametrize("seed", [2, 3, 4, 5, 6])
@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_sigterm_sweep(flavour: str, seed: int) -> None:
    _sigterm_run(flavour, seed)


# --- vehicles that stream nothing until asked ------------------------------------------------
def test_bridge_asks_for_streams_and_sends_no_pose_without_attitude() -> None:
    net = load_network(EXAMPLES / "paper-square.toml")
    world = build_world(net, layout("square", 4), "ardupilot", stream_on_request=True, process=True)
    for v in world.fleet.vehicles:
        v.yaw = 0.5  # 29 degrees: a pose with a zero attitude would show
    with world.fleet:
        source = DecodedSource(world.simulated_notifications(seed=2, duration_s=120.0), net)
        bridge = Bridge(world.bridge_config(), source).start()
        next_look = [0.0]

        def every_vehicle_has_poses() -> bool:  # asked twice a second: each look asks the fleet's process
            if time.monotonic() < next_look[0]:
                return False
            next_look[0] = time.monotonic() + 0.5
            return all(v.counters.received.get("ODOMETRY", 0) > 10 for v in world.fleet.vehicles)

        try:
            bridge.run(every_vehicle_has_poses, duration_s=60.0)
        finally:
            bridge.close()
    assert bridge.stats.withheld_why.get("no ATTITUDE", 0) >= 1
    for v in world.fleet.vehicles:
        asked = {int(c.params[0]) for c in v.commands if c.name == "MAV_CMD_SET_MESSAGE_INTERVAL"}
        assert {30, 32, 193, 245, 1} <= asked  # ATTITUDE, LOCAL_POSITION_NED, EKF_STATUS_REPORT, EXTENDED_SYS_STATE
        assert v.counters.received.get("ODOMETRY", 0) > 10
        assert v.ev_yaw == pytest.approx(0.5, abs=1e-3)


def test_link_lost_in_flight_holds_everyone_and_resumes_when_it_is_back(tmp_path: Path) -> None:
    net = load_network(EXAMPLES / "paper-square.toml")
    world = build_world(net, layout("square", 4), "ardupilot", ekf_start_s=1.0, process=True)
    mission = load_mission(EXAMPLES / "demo-mission.toml")
    cut: dict[str, float] = {}

    def cut_link(flight: FormationFlight) -> None:
        while not any(w.startswith("holding square") for _, w in flight.log.events):
            if flight.done.is_set():
                return
            time.sleep(0.02)
        t = world.vehicle(2).t
        world.vehicle(2).update(faults=Faults(down_from_s=t, down_until_s=t + 2.5))  # nothing in or out for 2.5 s
        cut["at"] = time.monotonic()

    with world.fleet:
        flight = _fly(world, mission, during=cut_link)
    events = [what for _, what in flight.log.events]
    # the first sign may be the link's silence or the pose it can no longer be sent (no ATTITUDE, no height)
    assert "at" in cut and any(w.startswith(("vehicle 2: link lost", "vehicle 2: pose stale")) for w in events), events
    assert "every vehicle back: resuming" in events
    assert flight.state == "done", events[-10:]
    assert [w for w in events if w.startswith("holding ")][-1] == "holding square for 3.0 s"
    for n in flight.nodes:
        assert not world.vehicle(n).armed and world.vehicle(n).true_pos[2] == 0.0
