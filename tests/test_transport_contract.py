"""One contract, every transport: pygatt's GATTTool backend against the emulated gatttool,
and bumble on a LocalLink against simulated DWM1001 peripherals."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from sitl.dwm_network import static_positions
from uwb2mav.ble.acquisition import Acquisition, WatchdogPolicy
from uwb2mav.ble.decoding import NotificationDecoder
from uwb2mav.ble.dwm1001 import LocationDataMode
from uwb2mav.ble.transports import open_adapter
from uwb2mav.ranges import Notification
from uwb2mav.stats import TagStats

from .conftest import assert_undisturbed, two_tag_network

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
        mapped = {}
        for addr, f in faults.items():
            m = {"drop_after_s": f.get("drop"), "stall_after_s": f.get("stall"),
                 "mtu_max": 23 if f.get("refuse_mtu") else 247}
            if f.get("hang") is not None:
                m.update(hang_after_s=f["hang"][0], hang_for_s=f["hang"][1], hang_survives_reconnect=f["hang"][2])
            mapped[addr] = m
        self.ble.scenario(two_tag_network(), TRUTH, seed=3, mode=int(mode), faults=mapped)
        return open_adapter("gatttool")


class BumbleBench(Bench):
    kind = "bumble"

    def __init__(self) -> None:
        self.world = None

    def adapter(self, faults: dict[str, dict], mode: LocationDataMode):  # noqa: ANN201
        from sitl.bumble_source import BumbleWorld

        self.world = BumbleWorld(two_tag_network(), static_positions(TRUTH), seed=3, mode=mode)
        # faults are timed from each tag's first notification (BumbleWorld.later), as the emulated
        # gatttool times its own from the notifications' enabling: timed from the world's start, a
        # loaded machine's slow connect saw a drop fire before the link was up, and no drop at all
        for addr, f in faults.items():
            if f.get("refuse_mtu"):
                self.world.peripherals[addr].refuse_mtu()
            if f.get("drop") is not None:
                self.world.later(f["drop"], lambda p: p.disconnect(), addr)
            if f.get("stall") is not None:
                self.world.later(f["stall"], lambda p: p.stall(), addr)
            if f.get("hang") is not None:
                after, duration, survives = f["hang"]
                self.world.later(after, lambda p, d=duration, s=survives: p.hang(d, s), addr)
        return self.world.adapter

    def close(self) -> None:
        if self.world is not None:
            self.world.close()


@pytest.fixture(params=["gatttool", "bumble"])
def bench(request: pytest.FixtureRequest, emulated_ble) -> Iterator[Bench]:  # noqa: ANN001
    b = GatttoolBench(emulated_ble) if request.param == "gatttool" else BumbleBench()
    yield b
    b.close()


def stream(bench: Bench, done: Callable[[dict[str, TagStats]], bool], faults: dict | None = None,
           mode: LocationDataMode = LocationDataMode.DISTANCES, mtu: int = 247,
           deadline_s: float = 30.0, stall_timeout_s: float = 0.5) -> tuple[NotificationDecoder, list]:
    """Stream both tags until ``done(stats)`` holds; fail if that takes longer than ``deadline_s``."""
    net = two_tag_network()
    decoder = NotificationDecoder(net)
    ranges: list = []

    def sink(note: Notification) -> None:
        ranges.extend(decoder.decode(note))

    policy = WatchdogPolicy(stall_timeout_s=stall_timeout_s, connect_timeout_s=3.0, backoff_initial_s=0.2, mtu=mtu)
    acq = Acquisition(bench.adapter(faults or {}, mode), [TAG2, TAG3], sink, policy, decoder.stats)
    acq.start()
    try:
        end = time.monotonic() + deadline_s
        while not done(decoder.stats):
            assert time.monotonic() < end, f"not done within {deadline_s} s: {decoder.stats}"
            time.sleep(0.05)
    finally:
        acq.stop()
    return decoder, ranges


def streaming_after_gap(s: TagStats, gaps: int, seconds: float) -> bool:
    """``s`` shows ``gaps`` gaps and has streamed ``seconds`` since the last one closed."""
    return len(s.gaps) >= gaps and s.last_t is not None and s.last_t - sum(s.gaps[-1]) > seconds


def test_connect_subscribe_decode(bench: Bench) -> None:
    decoder, ranges = stream(bench, lambda st: st[TAG2].count >= 12 and st[TAG3].count >= 12)
    net = two_tag_network()
    for addr in (TAG2, TAG3):
        assert decoder.stats[addr].decode_errors == 0
    for r in ranges[-20:]:
        i, j = net.edge(r.tag, r.anchor)
        assert r.distance_m == pytest.approx(np.linalg.norm(TRUTH[i] - TRUTH[j]), abs=0.15)


def test_watchdog_resubscribes_a_stalled_stream(bench: Bench) -> None:
    decoder, _ = stream(bench, lambda st: streaming_after_gap(st[TAG2], 1, 1.0) and st[TAG3].count >= 30,
                        {TAG2: {"stall": 1.0}})
    s = decoder.stats[TAG2]
    assert len(s.gaps) == 1 and s.reconnects == 0 and s.resubscribes == 1
    assert_undisturbed(decoder.stats[TAG3], 0.5)


def streaming_after_reconnect(s: TagStats, seconds: float) -> bool:
    reconnects = [t for t, what in s.events if what == "reconnect"]
    return bool(reconnects) and s.last_t is not None and s.last_t - reconnects[-1] > seconds


def test_reconnects_a_dropped_link(bench: Bench) -> None:
    # the drop is seen at once (gatttool prints it; bumble signals it), so the gap may be under the 0.25 s threshold
    decoder, _ = stream(bench, lambda st: streaming_after_reconnect(st[TAG3], 0.5) and st[TAG2].count >= 30,
                        {TAG3: {"drop": 1.0}})
    s = decoder.stats[TAG3]
    assert s.reconnects == 1 and s.resubscribes == 0
    assert all(duration < 2.0 for _, duration in s.gaps)
    assert_undisturbed(decoder.stats[TAG2], 0.5)


def _first_after(events: list[tuple[float, str]], what: str, t: float) -> float:
    return next(te for te, w in events if w == what and te > t)


def test_watchdog_reconnects_a_hung_link(bench: Bench) -> None:
    """A 6 s hang: resubscribe at ~1 s, reconnect at ~2 s, streaming again within 3 s of the hang's end."""
    stall = 1.0  # the default --stall-timeout
    decoder, _ = stream(bench, lambda st: streaming_after_gap(st[TAG2], 1, 1.0),
                        {TAG2: {"hang": (1.0, 6.0, True)}}, deadline_s=40.0, stall_timeout_s=stall)
    s = decoder.stats[TAG2]
    # one gap is the hang; the resubscription the watchdog wrote during it is carried out when
    # the link answers again (bumble writes the CCCD off, then on), which may pause the stream briefly
    hangs = [g for g in s.gaps if g[1] > 1.0]
    assert len(hangs) == 1, s.gaps
    assert all(d < 0.5 for t, d in s.gaps if (t, d) not in hangs), s.gaps
    start, duration = hangs[0]
    # the hang starts within one 10 Hz period after the last notification before the gap
    resub, reconn = (_first_after(s.events, what, start) - start for what in ("resubscribe", "reconnect"))
    print(f"{bench.kind}: resubscribe at {resub:.2f} s, reconnect at {reconn:.2f} s, streaming again "
          f"{duration - 6.0:+.2f} s after the 6 s hang ended "
          f"({s.resubscribes} resubscribes, {s.reconnects} reconnects)")
    assert 6.0 - 0.05 < duration < 6.0 + 0.1 + 3.0
    # a loaded machine's pause only ever delays the watchdog's thread, so the bounds above are wider than
    # below; a watchdog that waits two stall timeouts before resubscribing (2.0 s), or three before
    # reconnecting (3.0 s), or acts early, still fails
    assert stall - 0.35 < resub < stall + 0.6, resub
    assert 2 * stall - 0.5 < reconn < 2 * stall + 0.8, reconn
    assert s.reconnects >= 1 and s.resubscribes >= 2
    assert_undisturbed(decoder.stats[TAG3], stall)


def test_a_hung_connection_is_cured_by_the_reconnect(bench: Bench) -> None:
    decoder, _ = stream(bench, lambda st: streaming_after_gap(st[TAG2], 1, 1.0),
                        {TAG2: {"hang": (1.0, 20.0, False)}})
    s = decoder.stats[TAG2]
    start, duration = s.gaps[0]
    assert s.reconnects == 1 and s.resubscribes == 1
    assert 2 * 0.5 < duration < 2 * 0.5 + 2.0  # two stall timeouts, then one reconnect


def test_truncation_at_default_mtu_and_not_after_exchange(bench: Bench) -> None:
    both = LocationDataMode.POSITION_AND_DISTANCES  # 29 bytes with two anchors
    decoder, _ = stream(bench, lambda st: st[TAG2].truncated >= 10 and st[TAG3].count >= 10,
                        {TAG2: {"refuse_mtu": True}}, mode=both)
    assert decoder.stats[TAG2].truncated == decoder.stats[TAG2].count
    assert decoder.stats[TAG3].truncated == 0
