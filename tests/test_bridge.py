"""The bridge against mock MAVLink endpoints: real pymavlink connections over loopback UDP."""

from __future__ import annotations

import math
import socket
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from sitl.closed_loop import build_world
from sitl.dwm_network import ErrorModel, SimulatedNetwork, static_positions
from sitl.layouts import layout
from sitl.scenarios import record_simulation
from sitl.source import SimulatedNotifications
from sitl.vehicle import free_udp_ports
from uwb2mav.bridge import Bridge
from uwb2mav.bridge_config import BridgeConfig, GroundStation, VehicleLink, load_bridge_config
from uwb2mav.errors import ConfigError
from uwb2mav.io.sources import DecodedSource
from uwb2mav.mavlink.mav import MavLink, mavlink, mavutil
from uwb2mav.mavlink.publisher import decode_ground_station
from uwb2mav.solver.geometry import to_gauge
from uwb2mav.solver.localization import crlb

from .conftest import EXAMPLES, SentPoses, uwb2mav_cmd, wait_until

TRUTH = layout("quadrilateral", 4)


class Endpoint:
    """A mock flight controller: a udpin pymavlink connection with its own reader thread."""

    def __init__(self, port: int, sysid: int, key: bytes | None = None) -> None:
        self.port = port
        self.sysid = sysid
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=sysid, source_component=1)
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True)
        self.messages: list = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        next_attitude = 0.0
        while not self._stop.is_set():
            msg = self.conn.recv_match(blocking=True, timeout=0.02)
            if msg is not None and msg.get_type() != "BAD_DATA":
                self.messages.append(msg)
            if self.messages and time.monotonic() >= next_attitude:  # the bridge sends no pose without it
                next_attitude = time.monotonic() + 0.05
                self.conn.mav.send(self.conn.mav.attitude_encode(int(time.monotonic() * 1e3) & 0xFFFFFFFF,
                                                                 0, 0, 0, 0, 0, 0))

    def of(self, kind: str) -> list:
        return [m for m in self.messages if m.get_type() == kind]

    def send(self, msg: object) -> None:
        self.conn.mav.send(msg)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self.conn.close()


def _config(network, ports, heading_deg: float = 0.0, **kw) -> BridgeConfig:
    vehicles = tuple(VehicleLink(k, f"udpout:127.0.0.1:{p}", 10 + k, "ardupilot", "odometry")
                     for k, p in enumerate(ports))
    return BridgeConfig(network, None, "sim://", vehicles, heading_rad=math.radians(heading_deg), **kw)


def _ned_30(xy) -> tuple[float, float]:  # noqa: ANN001
    """Relative (x, y) at heading 30 degrees: north = x cos h + y sin h, east = x sin h - y cos h."""
    c, s = math.cos(math.radians(30.0)), math.sin(math.radians(30.0))
    return c * xy[0] + s * xy[1], s * xy[0] - c * xy[1]


def _sim_source(network, seconds: float, seed: int = 3, speed: float | None = 1.0) -> DecodedSource:
    sim = SimulatedNetwork(network, static_positions(TRUTH), ErrorModel(), seed=seed)
    return DecodedSource(SimulatedNotifications(sim, speed=speed, duration_s=seconds), network)


def _attitude_in(bridge: Bridge, system_ids: dict[int, int]) -> bool:
    """Every vehicle link (node: system id) has its vehicle's ATTITUDE, without which no pose goes out."""
    return all(bridge.vehicle_links[k].latest(s, "ATTITUDE") is not None for k, s in system_ids.items())


def test_each_vehicle_gets_only_its_own_pose(paper_network) -> None:
    ports = free_udp_ports(4)
    endpoints = [Endpoint(p, 10 + k) for k, p in enumerate(ports)]
    solutions = []
    bridge = Bridge(_config(paper_network, ports, heading_deg=30.0), _sim_source(paper_network, 120.0)).start()
    bridge.listeners.append(lambda frame, sol: solutions.append(sol))
    poses = SentPoses(bridge)
    try:
        assert wait_until(lambda: _attitude_in(bridge, {k: 10 + k for k in range(4)}), 60.0)
        bridge.run(lambda: min(bridge.stats.sent.get(k, 0) for k in range(4)) >= 28, duration_s=60.0)
        assert wait_until(lambda: all(len(e.of("ODOMETRY")) >= bridge.stats.sent[k] for k, e in enumerate(endpoints)),
                          30.0)
    finally:
        bridge.close()
        for e in endpoints:
            e.close()
    # one pose per good frame, each on its own vehicle's link; a frame is withheld only while its
    # vehicle's ATTITUDE is stale (never on an idle machine: the endpoints answer at 20 Hz)
    poses.assert_withheld_only_for_stale_attitude()
    for k, e in enumerate(endpoints):
        odo = e.of("ODOMETRY")
        assert e.of("VISION_POSITION_ESTIMATE") == []
        good = [s for s in solutions if s.good(k)]
        assert len(odo) == len(poses.sent[k]) == bridge.stats.sent[k] >= 28
        assert len(poses.sent[k]) + len(poses.withheld_ages[k]) == len(good) >= 0.9 * len(solutions)
        for msg, sol in zip(odo, poses.sent[k], strict=True):
            n, east = _ned_30(sol.positions[k])
            assert abs(msg.x - n) < 1e-3 and abs(msg.y - east) < 1e-3 and msg.z == 0.0
            assert msg.frame_id == mavlink.MAV_FRAME_LOCAL_FRD and msg.child_frame_id == mavlink.MAV_FRAME_BODY_FRD
            assert msg.get_srcSystem() == 245 and msg.get_srcComponent() == 191
            others = [_ned_30(sol.positions[j]) for j in range(4) if j != k]
            assert all(math.hypot(msg.x - o[0], msg.y - o[1]) > 0.5 for o in others)  # no cross-delivery
        times = [m.time_usec for m in odo]
        assert all(b > a for a, b in zip(times, times[1:], strict=False))


def test_heartbeat_and_mavlink2_framing_on_the_wire(paper_network) -> None:
    port = free_udp_ports(1)[0]
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.bind(("127.0.0.1", port))
    raw.settimeout(3.0)
    cfg = BridgeConfig(paper_network, None, "sim://", (VehicleLink(1, f"udpout:127.0.0.1:{port}", 11, "px4",
                                                                   "odometry"),), system_id=77)
    bridge = Bridge(cfg, _sim_source(paper_network, 60.0)).start()
    packets: list[bytes] = []

    def answer() -> None:  # with the ATTITUDE without which no pose goes out
        fc = mavlink.MAVLink(None, srcSystem=11, srcComponent=1)
        while len(packets) <= 40:
            try:
                data, peer = raw.recvfrom(1024)
            except (TimeoutError, OSError):
                break
            packets.append(data)
            raw.sendto(fc.attitude_encode(len(packets), 0, 0, 0, 0, 0, 0).pack(fc), peer)

    responder = threading.Thread(target=answer, daemon=True)
    responder.start()
    try:
        assert wait_until(lambda: _attitude_in(bridge, {1: 11}), 60.0)
        bridge.run(lambda: bridge.stats.sent.get(1, 0) >= 3, duration_s=60.0)
        responder.join(5.0)
    finally:
        bridge.close()
        raw.close()
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    msgs = []
    for p in packets:
        assert p[0] == 0xFD  # MAVLink 2 magic
        msgs += parser.parse_buffer(p) or []
    beats = [m for m in msgs if m.get_type() == "HEARTBEAT"]
    assert beats
    hb = beats[0]
    assert (hb.type, hb.autopilot) == (mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID)
    assert hb.get_srcSystem() == 77 and hb.get_srcComponent() == 191 and hb.mavlink_version == 3
    odo = [m for m in msgs if m.get_type() == "ODOMETRY"]
    assert odo and odo[0].estimator_type == mavlink.MAV_ESTIMATOR_TYPE_VISION
    q = np.array(odo[0].q)
    assert abs(np.linalg.norm(q) - 1) < 1e-6


def test_signing(paper_network, tmp_path: Path) -> None:
    key, wrong = bytes(range(32)), bytes(range(1, 33))
    ports = free_udp_ports(2)
    right_ep, wrong_ep = Endpoint(ports[0], 10, key), Endpoint(ports[1], 11, wrong)
    cfg = BridgeConfig(paper_network, None, "sim://", (
        VehicleLink(0, f"udpout:127.0.0.1:{ports[0]}", 10, "ardupilot", "odometry"),
        VehicleLink(1, f"udpout:127.0.0.1:{ports[1]}", 11, "ardupilot", "odometry")), signing_key=key)
    bridge = Bridge(cfg, _sim_source(paper_network, 120.0)).start()
    try:
        def chatter() -> None:
            for _ in range(15):
                for ep in (right_ep, wrong_ep):
                    ep.send(ep.conn.mav.heartbeat_encode(2, 3, 0, 0, 4))
                time.sleep(0.1)

        t = threading.Thread(target=chatter)
        t.start()
        assert wait_until(lambda: _attitude_in(bridge, {0: 10}), 60.0)
        # until the right key has had its poses, the chatter is over and the wrong key has
        # rejected two of the bridge's messages
        bridge.run(lambda: bridge.stats.sent.get(0, 0) > 10 and not t.is_alive()
                   and wrong_ep.conn.mav.signing.badsig_count >= 2, duration_s=60.0)
        t.join()
        assert wait_until(lambda: len(right_ep.of("ODOMETRY")) >= bridge.stats.sent[0], 30.0)
    finally:
        bridge.close()
        right_ep.close()
        wrong_ep.close()
    assert len(right_ep.of("ODOMETRY")) > 10  # the bridge's signed messages pass the right key
    # the wrong key rejects the bridge's heartbeats (and the bridge its ATTITUDE, so no pose goes out)
    assert wrong_ep.of("ODOMETRY") == [] and wrong_ep.conn.mav.signing.badsig_count >= 2
    assert bridge.vehicle_links[0].latest(10, "HEARTBEAT") is not None
    assert bridge.vehicle_links[1].latest(11, "HEARTBEAT") is None  # wrong key: rejected
    assert bridge.vehicle_links[1].stats.rejected > 0 or bridge.vehicle_links[1].badsig_count > 0


def test_allow_list(paper_network) -> None:
    ports = free_udp_ports(1)
    ep = Endpoint(ports[0], 99)
    cfg = BridgeConfig(paper_network, None, "sim://", (VehicleLink(0, f"udpout:127.0.0.1:{ports[0]}", 10,
                                                                   "ardupilot", "odometry"),),
                       allow_sysids=frozenset({10}))
    bridge = Bridge(cfg, _sim_source(paper_network, 1.0)).start()
    try:
        assert wait_until(lambda: ep.messages, 60.0)  # a udpin endpoint sends nothing before it heard the bridge
        for _ in range(5):
            ep.send(ep.conn.mav.heartbeat_encode(2, 3, 0, 0, 4))
            time.sleep(0.05)
        bridge.run(lambda: False)
        assert wait_until(lambda: bridge.vehicle_links[0].stats.rejected >= 3, 30.0)
    finally:
        bridge.close()
        ep.close()
    assert bridge.vehicle_links[0].stats.rejected >= 3 and bridge.vehicle_links[0].latest(99, "HEARTBEAT") is None


def test_endpoint_disappears_and_returns(paper_network) -> None:
    port = free_udp_ports(1)[0]
    cfg = BridgeConfig(paper_network, None, "sim://", (VehicleLink(2, f"udpout:127.0.0.1:{port}", 12, "ardupilot",
                                                                   "odometry"),))
    ep = Endpoint(port, 12)
    bridge = Bridge(cfg, _sim_source(paper_network, 120.0)).start()
    done = threading.Event()
    gone: list[float] = []
    """When the endpoint closed and when it was back (monotonic: the range clock's)."""
    frame_times: list[float] = []
    bridge.listeners.append(lambda frame, _sol: frame_times.append(frame.t))

    def juggle() -> None:
        nonlocal ep
        time.sleep(1.0)
        gone.append(time.monotonic())
        ep.close()  # gone: sends now hit a closed port
        time.sleep(1.0)
        ep = Endpoint(port, 12)
        gone.append(time.monotonic())
        done.set()

    t = threading.Thread(target=juggle)
    t.start()
    try:  # until the endpoint, back, has had ten poses
        bridge.run(lambda: done.is_set() and len(ep.of("ODOMETRY")) >= 10, duration_s=60.0)
    finally:
        t.join()
        bridge.close()
        ep.close()
    assert done.is_set()
    assert len(ep.of("ODOMETRY")) >= 10  # resumed after the endpoint came back
    assert sum(gone[0] <= ft < gone[1] for ft in frame_times) >= 9  # and solved on while it was gone


def test_stale_source_stops_sends_within_two_frames(paper_network) -> None:
    ports = free_udp_ports(4)
    endpoints = [Endpoint(p, 10 + k) for k, p in enumerate(ports)]
    cfg = _config(paper_network, ports)
    sim = SimulatedNetwork(paper_network, static_positions(TRUTH), ErrorModel(), seed=4)
    bridge = Bridge(cfg, _sim_source(paper_network, 0.1)).start()
    # the ranges below are fed far faster than real time: start once every vehicle's ATTITUDE is in,
    # which a loaded machine may take longer to bring than the whole feed
    assert wait_until(lambda: all(bridge.vehicle_links[k].latest(10 + k, "ATTITUDE") is not None
                                  for k in range(4)), 60.0)
    sent_at: dict[int, list[float]] = {k: [] for k in range(4)}
    from uwb2mav.ble.decoding import NotificationDecoder

    decoder = NotificationDecoder(paper_network)
    from uwb2mav.ranges import Notification

    stop_t = 2.0
    try:
        t = 0.0
        while t < 3.0:
            t += 0.01
            for when, addr, value in sim.step(t):
                if when > stop_t and addr == "C4:0B:3A:1D:00:03":  # node 3's tag goes silent
                    continue
                before = dict(bridge.stats.sent)
                for frame, _sol in bridge.feed(decoder.decode(Notification(when, when, addr, value))):
                    for k in range(4):
                        if bridge.stats.sent.get(k, 0) > before.get(k, 0):
                            sent_at[k].append(frame.t)
                    before = dict(bridge.stats.sent)
    finally:
        bridge.close()
        for e in endpoints:
            e.close()
    assert max(sent_at[3]) <= stop_t + 2 * cfg.period_s
    assert max(sent_at[2]) > 2.8  # the others keep going


def test_replay_max_reaches_mock_vehicles_and_writes_positions(tmp_path: Path) -> None:
    out = tmp_path / "positions.csv"
    proc = subprocess.run(uwb2mav_cmd("replay", str(EXAMPLES / "demo-session.jsonl"), "--config",
                                      str(EXAMPLES / "bridge-demo.toml"), "--speed", "max", "--vehicles", "sitl",
                                      "--positions-out", str(out)), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    lines = [line for line in proc.stdout.splitlines() if "vehicle node" in line]
    assert len(lines) == 4
    for line in lines:
        sent = int(line.split(":")[1].split()[0])
        fused = int(line.split("fused ")[1].split()[0])
        assert sent > 150 and fused >= 0.9 * sent
    rows = out.read_text().splitlines()
    assert rows[0] == "t,node,x,y,cov_xx,cov_xy,cov_yy,flags"
    data = np.array([[float(v) for v in r.split(",")] for r in rows[1:]])
    node2 = data[(data[:, 1] == 2) & (data[:, 7] == 0)]
    assert np.allclose(np.median(node2[:, 2:4], axis=0), to_gauge(layout("square", 4))[2], atol=0.03)


def test_monitor_decodes_the_ground_station_link(paper_network) -> None:
    port = free_udp_ports(1)[0]
    view: dict = {}
    monitor = MavLink(f"udpin:127.0.0.1:{port}", 254, 190, name="monitor")
    monitor.on_message(lambda m: decode_ground_station(m, view))
    monitor.start(heartbeat_hz=0)
    cfg = BridgeConfig(paper_network, None, "sim://", (), (GroundStation(f"udpout:127.0.0.1:{port}", 5.0),))
    bridge = Bridge(cfg, _sim_source(paper_network, 2.0)).start()
    try:
        bridge.run(lambda: False)
        time.sleep(0.3)
    finally:
        bridge.close()
        monitor.close()
    assert sorted(view["nodes"]) == [0, 1, 2, 3]
    truth = to_gauge(TRUTH)
    for k, node in view["nodes"].items():
        assert math.hypot(node["x"] - truth[k][0], node["y"] - truth[k][1]) < 0.25
        assert node["flags"] in (0, 2)
    assert view["nodes"][2]["cov"][0, 0] > 0
    assert 8 < view["health"]["t0_hz"] < 12 and view["health"]["uwb_rms"] < 0.1
    proc_port = free_udp_ports(1)[0]
    cfg2 = BridgeConfig(paper_network, None, "sim://", (), (GroundStation(f"udpout:127.0.0.1:{proc_port}", 5.0),))
    mon = subprocess.Popen(uwb2mav_cmd("monitor", "--link", f"udpin:127.0.0.1:{proc_port}", "--duration", "3"),
                           stdout=subprocess.PIPE, text=True)
    try:  # streaming from the moment the monitor listens (it says so) until its 3 s are over
        assert "listening on" in mon.stdout.readline()
        bridge2 = Bridge(cfg2, _sim_source(paper_network, 120.0)).start()
        try:
            bridge2.run(lambda: mon.poll() is not None, duration_s=60.0)
        finally:
            bridge2.close()
        printed, _ = mon.communicate(timeout=60)
    finally:
        mon.kill()
    assert "node" in printed and "uwb_rms" in printed
    assert any(line.split()[:1] == ["3"] for line in printed.splitlines())


def test_closed_loop_hover_fused_positions_within_three_crlb(paper_network) -> None:
    world = build_world(paper_network, TRUTH, process=True)
    errors = []
    with world.fleet:
        bridge = Bridge(world.bridge_config(), DecodedSource(world.simulated_notifications(seed=2, duration_s=120.0),
                                                              paper_network)).start()
        assert wait_until(lambda: _attitude_in(bridge, {k: world.vehicle(k).system_id for k in range(4)}), 60.0)
        next_look = [0.0]

        def every_vehicle_fused() -> bool:  # asked twice a second: each look asks the fleet's process
            if time.monotonic() < next_look[0]:
                return False
            next_look[0] = time.monotonic() + 0.5
            return all(world.vehicle(k).counters.odometry_fused > 40 for k in range(4))

        def sample(frame, _sol) -> None:  # noqa: ANN001
            if frame.index > 10:
                errors.append([np.linalg.norm(world.vehicle(k).estimate[:2] - world.vehicle(k).true_pos[:2])
                               for k in range(4)])

        bridge.listeners.append(sample)
        try:
            bridge.run(every_vehicle_fused, duration_s=60.0)
        finally:
            bridge.close()
    rms = np.sqrt(np.mean(np.square(errors), axis=0))
    bound = crlb(TRUTH, paper_network.measurable_edges(), 0.03)
    assert np.all(rms[1:] < 3 * bound[1:]), (rms, bound)
    assert all(world.vehicle(k).counters.odometry_fused > 40 for k in range(4))


def test_same_seed_same_bytes(paper_network) -> None:
    def stream(seed: int) -> list:
        sim = SimulatedNetwork(paper_network, static_positions(TRUTH), ErrorModel(nlos_probability=0.02,
                               outlier_probability=0.01, dropout_probability=0.05, gap_probability=0.01),
                               seed=seed, mtu=23)
        return sim.step(20.0)

    a, b, c = stream(5), stream(5), stream(6)
    assert a == b and a != c
    assert len(a) > 550 and all(len(v) <= 20 for _, _, v in a)


def test_bridge_config_file(tmp_path: Path) -> None:
    cfg = load_bridge_config(EXAMPLES / "bridge-demo.toml")
    assert [v.system_id for v in cfg.vehicles] == [1, 2, 3, 4] and cfg.calibration is not None
    text = (EXAMPLES / "bridge-demo.toml").read_text()
    bad = tmp_path / "b.toml"
    for old, new, key in [('profile = "ardupilot"', 'profile = "inav"', "mavlink.profile"),
                          ("node = 3", "node = 9", "vehicles[3].node"),
                          ("sigma_m = 0.03", "sigma_m = -1", "localization.sigma_m"),
                          ("rate_hz = 2.0", "rate_hz = 2.0\ncolour = 1", "ground_stations[0].colour")]:
        bad.write_text(text.replace(old, new).replace('"paper-square.toml"', f'"{EXAMPLES}/paper-square.toml"')
                       .replace('"paper-calibration.toml"', f'"{EXAMPLES}/paper-calibration.toml"'))
        with pytest.raises(ConfigError, match=key.replace("[", r"\[").replace("]", r"\]")):
            load_bridge_config(bad)


def test_record_simulation_round_trip(tmp_path: Path, paper_network) -> None:
    path = record_simulation(tmp_path / "s.jsonl", paper_network, TRUTH, ErrorModel(), seed=1, duration_s=2.0)
    proc = subprocess.run(uwb2mav_cmd("inspect", str(path)), capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and "C4:0B:3A:1D:00:02" in proc.stdout


def test_run_command_records_writes_positions_and_stops_on_sigterm(tmp_path: Path) -> None:
    import signal

    rec, pos = tmp_path / "s.jsonl", tmp_path / "p.csv"
    proc = subprocess.Popen(uwb2mav_cmd("run", "--config", str(EXAMPLES / "bridge-demo.toml"), "--record", str(rec),
                                        "--positions-out", str(pos), "--quiet"), stdout=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and (not pos.exists() or pos.read_text().count("\n") < 40):
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0 and "frames" in out
    from uwb2mav.io.recording import RecordingReader

    reader = RecordingReader(rec)
    assert len(list(reader)) > 20 and not reader.torn_tail
    rows = pos.read_text().splitlines()
    assert rows[0] == "t,node,x,y,cov_xx,cov_xy,cov_yy,flags" and len(rows) > 40
    # the example calibration corrects the example biases: node 3 lands on its true corner
    last = [r.split(",") for r in rows[-4:]]
    node3 = next(r for r in last if r[1] == "3")
    assert math.hypot(float(node3[2]) - 3.0, float(node3[3]) - 3.0) < 0.25
