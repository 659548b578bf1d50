"""One contract, every transport: pygatt's GATTTool backend against the emulated gatttool,
and bumble on a LocalLink against simulated DWM1001 peripherals."""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest

from sitl.dwm_network import static_positions
from uwb2mav.ble.acquisition import Acquisition, WatchdogPolicy
from uwb2mav.ble.decoding import NotificationDecoder
from uwb2mav.ble.dwm1001 import LocationDataMode
from uwb2mav.ble.transports import open_adapter
from uwb2mav.ranges import Notification

from .conftest import two_tag_network

TRUTH = np.array([[0.0, 0.0], [4.0, 0.0], [1.0, 3.0], [3.5, 2.5]])
TAG2, TAG3 = "D0:00:00:00:00:02", "D0:00:00:00:00:03"


class Bench:
    """Starts an adapter for the network's tags with faults: drop, stall, refuse_mtu, mode."""

    kind = ""

    def adapter(self, faults: dict[str, dict], mode: LocationDataMode):  # noqa: ANN201
        raise NotImplementedError

    def close(self) -> None: ...


class GatttoolBench(Bench):
    kind = "gatttool"

    def __init__(self, emulated_ble) -> None:  # noqa: ANN001
        self.ble = emulated_ble

    def adapter(self, faults: dict[str, dict], mode: LocationDataMode):  # noqa: ANN201
        mapped = {addr: {"drop_after_s": f.get("drop"), "stall_after_s": f.get("stall"),
                         "mtu_max": 23 if f.get("refuse_mtu") else 247} for addr, f in faults.items()}
        self.ble.scenario(two_tag_network(), TRUTH, seed=3, mode=int(mode), faults=mapped)
        return open_adapter("gatttool")


class BumbleBench(Bench):
    kind = "bumble"

    def __init__(self) -> None:
        self.world = None

    def adapter(self, faults: dict[str, dict], mode: LocationDataMode):  # noqa: ANN201
        from sitl.bumble_source import BumbleWorld

        self.world = BumbleWorld(two_tag_network(), static_positions(TRUTH), seed=3, mode=mode)
        for addr, f in faults.items():
            if f.get("refuse_mtu"):
                self.world.peripherals[addr].refuse_mtu()
            if f.get("drop") is not None:
                self.world.later(f["drop"] + 0.3, lambda p: p.disconnect(), addr)
            if f.get("stall") is not None:
                self.world.later(f["stall"] + 0.3, lambda p: p.stall(), addr)
        return self.world.adapter

    def close(self) -> None:
        if self.world is not None:
            self.world.close()


@pytest.fixture(params=["gatttool", "bumble"])
def bench(request: pytest.FixtureRequest, emulated_ble) -> Iterator[Bench]:  # noqa: ANN001
    b = GatttoolBench(emulated_ble) if request.param == "gatttool" else BumbleBench()
    yield b
    b.close()


def stream(bench: Bench, seconds: float, faults: dict | None = None,
           mode: LocationDataMode = LocationDataMode.DISTANCES, mtu: int = 247) -> tuple[NotificationDecoder, list]:
    net = two_tag_network()
    decoder = NotificationDecoder(net)
    ranges: list = []

    def sink(note: Notification) -> None:
        ranges.extend(decoder.decode(note))

    policy = WatchdogPolicy(stall_timeout_s=0.5, connect_timeout_s=3.0, backoff_initial_s=0.2, mtu=mtu)
    acq = Acquisition(bench.adapter(faults or {}, mode), [TAG2, TAG3], sink, policy, decoder.stats)
    acq.start()
    try:
        time.sleep(seconds)
    finally:
        acq.stop()
    return decoder, ranges


def test_connect_subscribe_decode(bench: Bench) -> None:
    decoder, ranges = stream(bench, 3.5)
    net = two_tag_network()
    for addr in (TAG2, TAG3):
        assert decoder.stats[addr].count >= 12 and decoder.stats[addr].decode_errors == 0
    for r in ranges[-20:]:
        i, j = net.edge(r.tag, r.anchor)
        assert r.distance_m == pytest.approx(np.linalg.norm(TRUTH[i] - TRUTH[j]), abs=0.15)


def test_watchdog_resubscribes_a_stalled_stream(bench: Bench) -> None:
    decoder, _ = stream(bench, 6.0, {TAG2: {"stall": 1.0}})
    s = decoder.stats[TAG2]
    assert len(s.gaps) == 1 and s.reconnects == 0
    assert s.last_t - (s.gaps[0][0] + s.gaps[0][1]) > 1.0  # streaming again
    assert decoder.stats[TAG3].gaps == []


def test_reconnects_a_dropped_link(bench: Bench) -> None:
    decoder, _ = stream(bench, 8.0, {TAG3: {"drop": 1.0}})
    s = decoder.stats[TAG3]
    assert s.reconnects >= 1 and len(s.gaps) >= 1
    assert s.last_t - (s.gaps[-1][0] + s.gaps[-1][1]) > 0.5
    assert decoder.stats[TAG2].gaps == []


def test_truncation_at_default_mtu_and_not_after_exchange(bench: Bench) -> None:
    both = LocationDataMode.POSITION_AND_DISTANCES  # 29 bytes with two anchors
    decoder, _ = stream(bench, 3.0, {TAG2: {"refuse_mtu": True}}, mode=both)
    assert decoder.stats[TAG2].truncated >= 10 and decoder.stats[TAG2].truncated == decoder.stats[TAG2].count
    assert decoder.stats[TAG3].truncated == 0 and decoder.stats[TAG3].count >= 10
