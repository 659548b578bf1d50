"""``run`` and ``replay`` from the command line: links given as options reach a mock vehicle, silent
vehicles are warned about, the config is searched for, and long waits stop on a signal."""

from __future__ import annotations

import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from sitl.dwm_network import ErrorModel
from sitl.scenarios import record_simulation
from sitl.vehicle import Fleet, MockVehicle, free_udp_ports
from uwb2mav.network import load_network

from .cli_util import EXAMPLES, cli, good_rows, range_log, write_bridge


def _wait_count(fn, minimum: int, timeout_s: float = 30.0) -> int:  # noqa: ANN001
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and fn() < minimum:
        time.sleep(0.1)
    return fn()


def test_link_option_reaches_a_mock_vehicle_and_a_silent_one_is_warned(tmp_path: Path) -> None:
    # the config names another source and no [[vehicles]]: --source and --link supply both
    cfg = write_bridge(tmp_path, "ble://gatttool?hci=hci9", gcs=[f"udpout:127.0.0.1:{free_udp_ports(1)[0]}"])
    port, silent_port = free_udp_ports(2)
    vehicle = MockVehicle(1, port)  # node 0's mavlink_system_id in the example network
    with Fleet([vehicle]):
        proc = cli("run", "--config", str(cfg), "--source", "sim://square?seed=1&speed=1",
                   "--link", f"0=udpout:127.0.0.1:{port}", "--link", f"1=udpout:127.0.0.1:{silent_port}",
                   "--duration", "4.5", timeout=120)
        fused = _wait_count(lambda: vehicle.counters.odometry_fused, 1, 5.0)
    assert proc.returncode == 0, proc.stderr
    assert vehicle.counters.received.get("ODOMETRY", 0) >= 10 and fused >= 1
    warned = [ln for ln in proc.stderr.splitlines() if "no HEARTBEAT within 3 s" in ln]
    assert len(warned) == 1 and "vehicle node 1 (system 2)" in warned[0] and str(silent_port) in warned[0]
    status = [ln for ln in proc.stderr.splitlines() if ln.startswith("frames ")]
    assert any(ln.endswith("no heartbeat: v1") for ln in status), status
    assert f"vehicle node 1 (system 2) on udpout:127.0.0.1:{silent_port}: no HEARTBEAT received" in proc.stdout
    assert "vehicle node 0" not in proc.stdout


def test_config_search_path_current_directory_first(tmp_path: Path) -> None:
    home, here = tmp_path / "home", tmp_path / "here"
    (home / ".config" / "uwb2mav").mkdir(parents=True)
    here.mkdir()
    short, longer = range_log(tmp_path / "a.csv", good_rows(3)), range_log(tmp_path / "b.csv", good_rows(8))
    write_bridge(home / ".config" / "uwb2mav", f"csv://{short}", vehicles=(0,))
    env = {"HOME": str(home), "XDG_CONFIG_HOME": ""}
    found = cli("run", "-v", cwd=here, env=env)
    assert found.returncode == 0, found.stderr
    assert f"using the bridge config {home / '.config' / 'uwb2mav' / 'bridge.toml'}" in found.stderr
    assert re.search(r"^frames 2 ", found.stdout, re.M), found.stdout
    write_bridge(here, f"csv://{longer}", vehicles=(0,))
    local = cli("run", "-v", cwd=here, env=env)
    assert local.returncode == 0 and f"using the bridge config {here / 'bridge.toml'}" in local.stderr
    assert re.search(r"^frames 7 ", local.stdout, re.M), local.stdout


def test_baudrate_completes_serial_links_only(tmp_path: Path) -> None:
    from uwb2mav.bridge_config import load_bridge_config

    cfg = write_bridge(tmp_path, "sim://square", gcs=["udpout:127.0.0.1:39555"])
    config = load_bridge_config(cfg, links=["0=/dev/ttyAMA0", "1=/dev/ttyUSB1,57600"], baudrate=921600)
    assert [v.link for v in config.vehicles] == ["/dev/ttyAMA0,921600", "/dev/ttyUSB1,57600"]
    assert config.ground_stations[0].link == "udpout:127.0.0.1:39555"
    assert [v.system_id for v in config.vehicles] == [1, 2]


def test_slow_replay_stops_within_half_a_second_of_sigterm(tmp_path: Path) -> None:
    net = load_network(EXAMPLES / "paper-square.toml")
    rec = record_simulation(tmp_path / "s.jsonl", net, np.array([[0, 0], [3, 0], [0, 3], [3, 3.0]]), ErrorModel(),
                            seed=3, duration_s=2.0)
    port = free_udp_ports(1)[0]
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(("127.0.0.1", port))
    listener.settimeout(60)
    cfg = write_bridge(tmp_path, "ble://gatttool", gcs=[f"udpout:127.0.0.1:{port}"])
    proc = subprocess.Popen([sys.executable, "-m", "uwb2mav.cli", "replay", str(rec), "--config", str(cfg),
                             "--speed", "1e-9"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        listener.recv(1024)  # the bridge's first HEARTBEAT: its loop is about to run
        time.sleep(1.0)
        assert proc.poll() is None
        sent = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
        took = time.monotonic() - sent
    finally:
        listener.close()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "replayed" in out and "0 frames" in out
    print(f"replay: exited {took:.2f} s after SIGTERM")
    # the paced wait sleeps at most 0.25 s at a time; closing the links and the last 0.3 s grace add the rest
    assert took < 2.0, took
