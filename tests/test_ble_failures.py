"""What acquisition does when something is missing or odd: no BlueZ, no dongle, a start that fails
once, a recorder killed with SIGKILL, a tag in position mode."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from uwb2mav.ble.acquisition import WatchdogPolicy
from uwb2mav.ble.dwm1001 import LocationDataMode
from uwb2mav.ble.transports import AdapterUnavailable, open_adapter
from uwb2mav.cli import main
from uwb2mav.errors import TransportError
from uwb2mav.io.sources import open_source
from uwb2mav.network import save_network

from .conftest import ROOT, tag_network, tag_positions, uwb2mav_cmd

BRIDGE = """format = "uwb2mav-bridge"
version = 1
network = "net.toml"
[[vehicles]]
node = 0
link = "udpout:127.0.0.1:14999"
system_id = 1
"""


def _no_bluez(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    empty = tmp_path / "empty-bin"
    empty.mkdir()
    monkeypatch.setenv("PATH", str(empty))
    return save_network(tag_network(2), tmp_path / "net.toml")


@pytest.mark.parametrize("command", ["record", "run"])
def test_no_bluez_is_one_clear_error_at_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys,  # noqa: ANN001
                                            command: str) -> None:
    net = _no_bluez(tmp_path, monkeypatch)
    (tmp_path / "bridge.toml").write_text(BRIDGE)
    args = (["record", "--network", str(net), "--out", str(tmp_path / "s.jsonl"), "--duration", "30"]
            if command == "record" else ["run", "--config", str(tmp_path / "bridge.toml"), "--duration", "30"])
    t0 = time.monotonic()
    rc = main(args)
    elapsed = time.monotonic() - t0
    err = capsys.readouterr().err
    assert rc == 4 and elapsed < 2.0
    assert "gatttool not found" in err and "apt-get install bluez" in err and "ble://bumble" in err
    assert "retrying" not in err


def test_no_bluez_exits_non_zero_as_a_process(tmp_path: Path) -> None:
    net = save_network(tag_network(2), tmp_path / "net.toml")
    (tmp_path / "empty-bin").mkdir()
    env = {**os.environ, "PATH": str(tmp_path / "empty-bin"), "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(uwb2mav_cmd("record", "--network", str(net), "--out", str(tmp_path / "s.jsonl")),
                          env=env, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 4 and "apt-get install bluez" in proc.stderr
    assert proc.stderr.count("\n") == 1  # one line, no traceback


def test_scan_without_hcitool_names_what_to_do(emulated_ble, monkeypatch: pytest.MonkeyPatch, capsys) -> None:  # noqa: ANN001
    emulated_ble.scenario(tag_network(1), tag_positions(1))
    monkeypatch.setenv("PATH", str(emulated_ble.bin))  # the shim gatttool, no hcitool
    assert main(["scan", "--timeout", "1"]) == 4
    err = capsys.readouterr().err
    assert "hcitool" in err and "apt-get install bluez" in err and "--network" in err and "bumble" in err


def test_scan_bgapi_without_a_dongle(capsys) -> None:  # noqa: ANN001
    assert main(["scan", "--backend", "bgapi", "--port", "/dev/no-such-bled112"]) == 4
    err = capsys.readouterr().err
    assert "/dev/no-such-bled112 does not exist" in err and "ble://gatttool" in err


def test_bgapi_source_without_a_dongle_is_not_retried(tmp_path: Path) -> None:
    with pytest.raises(AdapterUnavailable, match="does not exist"):
        open_source("ble://bgapi?port=/dev/no-such-bled112", tag_network(1))


def test_scan_bumble_without_a_dongle(capsys) -> None:  # noqa: ANN001
    assert main(["scan", "--backend", "bumble", "--transport", "usb:99", "--timeout", "1"]) == 4
    err = capsys.readouterr().err
    assert "cannot open usb:99" in err and "ble://gatttool" in err


def test_scan_bumble_finds_and_reads_the_peripherals(capsys) -> None:  # noqa: ANN001
    from sitl.bumble_source import BumbleWorld
    from sitl.dwm_network import static_positions
    from uwb2mav.commands.scan import scan_devices

    net = tag_network(2)
    world = BumbleWorld(net, static_positions(np.asarray(tag_positions(2))))
    try:
        found = dict(world.adapter.scan(1.5))
        assert found == {"D0:00:00:00:01:00": "DW0B00", "D0:00:00:00:01:01": "DW0B01"}
        assert scan_devices(world.adapter, None, 1.5) == 0
    finally:
        world.close()
    out = capsys.readouterr().out
    assert out.count("tag, UWB active") == 2 and "0x0b01" in out


def _shim_failing_once(tmp_path: Path) -> Path:
    """A gatttool that exits at once on its first start and runs the emulator after."""
    bin_dir = tmp_path / "flaky-bin"
    bin_dir.mkdir()
    marker = tmp_path / "started-once"
    shim = bin_dir / "gatttool"
    shim.write_text(f'#!/bin/sh\nif [ ! -e "{marker}" ]; then touch "{marker}"; echo "hci0: busy"; exit 1; fi\n'
                    f'exec "{sys.executable}" -m sitl.gatttool_emulator "$@"\n')
    shim.chmod(0o755)
    return bin_dir


def test_a_failed_start_is_retryable(tmp_path: Path, emulated_ble, monkeypatch: pytest.MonkeyPatch) -> None:  # noqa: ANN001
    net = tag_network(1)
    emulated_ble.scenario(net, tag_positions(1))
    monkeypatch.setenv("PATH", f"{_shim_failing_once(tmp_path)}{os.pathsep}{os.environ['PATH']}")
    transport = open_adapter("gatttool").transport(net.tags[0].ble_address)
    try:
        with pytest.raises(TransportError) as err:
            transport.connect(5.0)
        assert not isinstance(err.value, AdapterUnavailable) and "hci0: busy" in str(err.value)
        transport.connect(5.0)  # pygatt's own start() would raise AttributeError here
        assert transport.connected
    finally:
        transport.close()


def _children(pid: int) -> set[int]:
    kids: set[int] = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        kids.update(int(c) for c in (task / "children").read_text().split())
    return kids


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's")
def test_gatttool_children_die_with_a_sigkilled_recorder(tmp_path: Path, emulated_ble) -> None:  # noqa: ANN001
    net = tag_network(3)
    emulated_ble.scenario(net, tag_positions(3))
    out = tmp_path / "s.jsonl"
    proc = subprocess.Popen(uwb2mav_cmd("record", "--network", str(save_network(net, tmp_path / "net.toml")),
                                        "--out", str(out), "--quiet"), env=emulated_ble.env)
    try:
        deadline = time.monotonic() + 120
        while not out.exists() or out.read_text().count("\n") < 20 or len(_children(proc.pid)) < 3:
            assert time.monotonic() < deadline and proc.poll() is None, "the recorder did not get going"
            time.sleep(0.1)
        children = _children(proc.pid)
        assert len(children) == 3
        proc.send_signal(signal.SIGKILL)  # the recorder only, not its process group
        proc.wait(10)
        deadline = time.monotonic() + 10
        while any(_alive(c) for c in children):
            assert time.monotonic() < deadline, f"gatttool children outlived the recorder: {children}"
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            proc.kill()


def test_position_mode_warns_counts_and_set_mode_restores_ranges(emulated_ble, caplog) -> None:  # noqa: ANN001
    net = tag_network(1)
    addr = net.tags[0].ble_address
    emulated_ble.scenario(net, tag_positions(1), mode=int(LocationDataMode.POSITION))
    policy = WatchdogPolicy(connect_timeout_s=5.0)
    with caplog.at_level(logging.WARNING), open_source("ble://gatttool", net, policy=policy) as source:
        deadline = time.monotonic() + 20
        while source.tag_stats[addr].position_only < 10:
            assert time.monotonic() < deadline
            assert not source.recv(0.2), "ranges from a tag in position mode"
    warnings = [r.getMessage() for r in caplog.records if "position" in r.getMessage()]
    assert len(warnings) == 1 and "--set-mode distances" in warnings[0] and addr in warnings[0]
    with open_source("ble://gatttool", net, policy=policy, set_mode=LocationDataMode.DISTANCES) as source:
        ranges: list = []
        deadline = time.monotonic() + 20
        while len(ranges) < 20:
            assert time.monotonic() < deadline
            ranges.extend(source.recv(0.2) or [])
        assert source.tag_stats[addr].position_only == 0
    assert {r.anchor for r in ranges} == {0x0A00, 0x0A01}


def test_gatttool_gone_after_start_stops_the_source(emulated_ble, monkeypatch: pytest.MonkeyPatch,  # noqa: ANN001
                                                   tmp_path: Path) -> None:
    net = tag_network(2)
    emulated_ble.scenario(net, tag_positions(2))
    source = open_source("ble://gatttool", net)  # gatttool is on PATH here
    (tmp_path / "empty-bin").mkdir()
    monkeypatch.setenv("PATH", str(tmp_path / "empty-bin"))
    t0 = time.monotonic()
    try:
        with pytest.raises(AdapterUnavailable, match="apt-get install bluez"):
            while time.monotonic() - t0 < 10:
                source.recv(0.1)
        assert time.monotonic() - t0 < 2.0
    finally:
        source.close()


def test_position_only_and_empty_counts_reach_the_ground_station_figures() -> None:
    from uwb2mav.ble.dwm1001 import LocationData, Position, encode_location_data
    from uwb2mav.bridge import Bridge
    from uwb2mav.bridge_config import load_bridge_config
    from uwb2mav.ranges import Notification

    config = load_bridge_config(ROOT / "examples" / "bridge-demo.toml")
    source = open_source(f"replay://{ROOT / 'examples' / 'demo-session.jsonl'}", config.network)
    bridge = Bridge(config, source)
    try:
        tag = config.network.tags[1]
        position = encode_location_data(LocationData.of(Position(1.0, 2.0, 0.0, 90)))
        for t, payload in [(1.0, position), (1.1, position), (1.2, b"")]:
            source.decoder.decode(Notification(t, t, tag.ble_address, payload))  # type: ignore[attr-defined]
        health = bridge.health()
        assert health["t1_pos"] == 2.0 and health["t1_empty"] == 1.0
        assert health["t0_pos"] == 0.0 and health["t0_empty"] == 0.0
    finally:
        bridge.close()
        source.close()
