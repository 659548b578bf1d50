"""The emulated gatttool: held against BlueZ's real one, and driven by pygatt's real backend."""

from __future__ import annotations

import re
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import pexpect
import pytest

from uwb2mav.ble import dwm1001 as dwm
from uwb2mav.ble.transports import open_adapter

from .conftest import ROOT, two_tag_network, wait_until

SCRIPT = ["sec-level low", "help", "bogus", "characteristics", "char-read-hnd 0x0011", "mtu 247", "disconnect"]


def transcript(command: str, env: dict[str, str] | None = None) -> list[bytes]:
    child = pexpect.spawn(command, env=env, timeout=5)
    child.expect(rb"\[LE\]> ")
    out = [child.before + child.after]
    for line in SCRIPT:
        child.sendline(line)
        child.expect(rb"\[LE\]> ")
        out.append(child.before + child.after)
    child.sendline("exit")
    child.expect(pexpect.EOF)
    out.append(child.before)
    return out


@pytest.mark.skipif(shutil.which("gatttool", path="/usr/bin:/bin") is None, reason="BlueZ gatttool not installed")
def test_disconnected_transcript_matches_real_gatttool(emulated_ble) -> None:
    real = transcript("/usr/bin/gatttool -i hci0 -I")
    fake = transcript(f"{sys.executable} -m sitl.gatttool_emulator -i hci0 -I",
                      env={**emulated_ble.env, "PYTHONPATH": str(ROOT)})
    assert real[0].startswith(b"\x1b[?2004h[                 ][LE]> ")
    assert fake == real


def test_pygatt_reads_characteristics_and_streams(emulated_ble) -> None:
    net = two_tag_network()
    truth = np.array([[0, 0], [4, 0], [1, 3], [3, 2]])
    emulated_ble.scenario(net, truth, seed=3)
    adapter = open_adapter("gatttool")
    transport = adapter.transport("D0:00:00:00:00:02")
    try:
        transport.connect(5)
        mode = dwm.decode_operation_mode(transport.read(dwm.OPERATION_MODE_UUID))
        assert mode.role == "tag" and mode.uwb_mode == "active"
        assert dwm.decode_device_info(transport.read(dwm.DEVICE_INFO_UUID)).uwb_address == 0x0B02
        assert transport.request_mtu(247) == 247
        got: list[bytes] = []
        transport.subscribe(dwm.LOCATION_DATA_UUID, lambda v, t, w: got.append(v))
        deadline = time.monotonic() + 3
        while len(got) < 10 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(got) >= 10
        d = dwm.decode_location_data(got[-1]).distances
        assert {x.address for x in d} == {0x0A00, 0x0A01}
        by = {x.address: x.distance_m for x in d}
        assert by[0x0A00] == pytest.approx(np.hypot(1, 3), abs=0.15)
        assert by[0x0A01] == pytest.approx(np.hypot(3, 3), abs=0.15)
        transport.write(dwm.LOCATION_DATA_MODE_UUID, dwm.encode_location_data_mode(dwm.LocationDataMode.POSITION))
        deadline = time.monotonic() + 5
        while dwm.decode_location_data(got[-1]).mode != dwm.LocationDataMode.POSITION:
            assert time.monotonic() < deadline, "the tag did not switch to position mode"
            time.sleep(0.05)
    finally:
        transport.close()
        adapter.close()


def test_default_mtu_truncates_position_and_distances(emulated_ble) -> None:
    net = two_tag_network()
    emulated_ble.scenario(net, [[0, 0], [4, 0], [1, 3], [3, 2]], mode=2,
                          faults={"D0:00:00:00:00:03": {"mtu_max": 23}})
    adapter = open_adapter("gatttool")
    transport = adapter.transport("D0:00:00:00:00:03")
    try:
        transport.connect(5)
        assert transport.request_mtu(247) == 23
        got: list[bytes] = []
        transport.subscribe(dwm.LOCATION_DATA_UUID, lambda v, t, w: got.append(v))
        deadline = time.monotonic() + 5
        while len(got) < 3:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert all(len(v) == 20 for v in got)
        with pytest.raises(dwm.TruncatedNotification):
            dwm.decode_location_data(got[0])
    finally:
        transport.close()


def _emulator(emulated_ble, *args: str) -> pexpect.spawn:  # noqa: ANN001
    child = pexpect.spawn(sys.executable, ["-m", "sitl.gatttool_emulator", *args, "-I"],
                          env={**emulated_ble.env, "PYTHONPATH": str(ROOT)}, timeout=5)
    child.expect(rb"\[LE\]> ")
    return child


def test_address_type_default_public_and_the_peer_refuses_it(emulated_ble) -> None:  # noqa: ANN001
    """interactive.c: ``connect <addr>`` means public; a random-static tag refuses that, accepts random."""
    emulated_ble.scenario(two_tag_network(), [[0, 0], [4, 0], [1, 3], [3, 2]])
    child = _emulator(emulated_ble)
    child.sendline("connect D0:00:00:00:00:02")
    child.expect(rb"Attempting to connect to D0:00:00:00:00:02\r\n")
    child.expect(rb"\x1b\[0;91mError: \x1b\[0mconnect error: Connection refused \(111\)\r\n")
    child.sendline("connect D0:00:00:00:00:02 random")
    child.expect(rb"Connection successful\r\n\x1b\[0;94m\[D0:00:00:00:00:02\]\x1b\[0m\[LE\]> ")
    child.sendline("exit")
    child.expect(pexpect.EOF)
    child = _emulator(emulated_ble, "-b", "D0:00:00:00:00:03", "-t", "random")
    child.sendline("connect")
    child.expect(rb"Connection successful")
    child.sendline("exit")
    child.expect(pexpect.EOF)


def _flock_held(path: Path) -> bool:
    """Some process holds a flock on ``path``: /proc/locks, which looks without taking it."""
    if not path.exists():
        return False
    held = re.compile(rf"FLOCK\s+\S+\s+\S+\s+\d+\s+[0-9a-f]+:[0-9a-f]+:{path.stat().st_ino}\s")
    return any(held.search(line) for line in Path("/proc/locks").read_text().splitlines() if "->" not in line)


def test_a_second_le_connect_on_the_adapter_is_busy(emulated_ble) -> None:  # noqa: ANN001
    emulated_ble.scenario(two_tag_network(), [[0, 0], [4, 0], [1, 3], [3, 2]], connect_delay_s=3.0)
    first, second = _emulator(emulated_ble), _emulator(emulated_ble)
    first.sendline("connect D0:00:00:00:00:02 random")
    first.expect(rb"Attempting to connect")
    # the first takes the adapter's slot just after saying so: a loaded machine may hold it up in between
    assert wait_until(lambda: _flock_held(emulated_ble.tmp / "hci0.le-connect.lock"), 30.0)
    t0 = time.monotonic()
    second.sendline("connect D0:00:00:00:00:03 random")
    second.expect(rb"\x1b\[0;91mError: \x1b\[0mconnect: Device or resource busy \(16\)\r\n")
    assert time.monotonic() - t0 < 2.5  # at once, while the first is still connecting
    first.expect(rb"Connection successful", timeout=10)
    second.sendline("connect D0:00:00:00:00:03 random")  # the slot is free again
    second.expect(rb"Connection successful", timeout=10)
    for child in (first, second):
        child.sendline("exit")
        child.expect(pexpect.EOF)


def test_a_peer_drop_prints_glib_s_warning_after_the_last_notification(emulated_ble) -> None:  # noqa: ANN001
    emulated_ble.scenario(two_tag_network(), [[0, 0], [4, 0], [1, 3], [3, 2]],
                          faults={"D0:00:00:00:00:02": {"drop_after_s": 0.35, "interleave_drop": True}})
    child = _emulator(emulated_ble)
    child.sendline("connect D0:00:00:00:00:02 random")
    child.expect(rb"Connection successful")
    child.sendline("char-write-req 0x0018 0100")
    child.expect(rb"Invalid file descriptor\.")
    seen = child.before
    assert seen.count(b"Notification handle = 0x0017 value: ") >= 3
    tail = seen[seen.rindex(b"Notification handle"):]
    assert re.search(rb" \r\n.*\r\n\(gatttool:\d+\): GLib-\x1b\[1;33mWARNING\x1b\[0m \*\*: "
                     rb"\x1b\[34m\d\d:\d\d:\d\d\.\d{3}\x1b\[0m: $", tail, re.DOTALL)
    child.sendline("exit")
    child.expect(pexpect.EOF)
