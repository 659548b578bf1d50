"""The emulated gatttool: held against BlueZ's real one, and driven by pygatt's real backend."""

from __future__ import annotations

import shutil
import sys
import time

import numpy as np
import pexpect
import pytest

from sitl.gatttool_emulator import SCENARIO_ENV
from uwb2mav.ble import dwm1001 as dwm
from uwb2mav.ble.transports import open_adapter

from .conftest import ROOT, two_tag_network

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
        time.sleep(0.5)
        assert dwm.decode_location_data(got[-1]).mode == dwm.LocationDataMode.POSITION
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
        time.sleep(0.6)
        assert got and all(len(v) == 20 for v in got)
        with pytest.raises(dwm.TruncatedNotification):
            dwm.decode_location_data(got[0])
    finally:
        transport.close()
    assert SCENARIO_ENV
