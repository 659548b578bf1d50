"""Bringing tags up on one adapter through pygatt's real GATTTool backend and the emulated gatttool:
one LE connect in flight (EBUSY or queued), absent tags, address types, no notification lost at a drop."""

from __future__ import annotations

import fcntl
import logging
import os
import threading
import time
from pathlib import Path

import pytest

from uwb2mav.ble import dwm1001 as dwm
from uwb2mav.ble.acquisition import Acquisition, WatchdogPolicy
from uwb2mav.ble.decoding import NotificationDecoder
from uwb2mav.ble.transports import ConnectFailed, open_adapter
from uwb2mav.network import Network
from uwb2mav.ranges import Notification
from uwb2mav.stats import TagStats

from .conftest import tag_network, tag_positions

ABSENT = "D0:00:00:00:0F:FF"


def bring_up(net: Network, deadline_s: float, extra: list[str] | None = None,
             policy: WatchdogPolicy | None = None) -> tuple[float, dict[str, TagStats]]:
    """Start an acquisition of ``extra`` + the network's tags; wait until each tag of the network has
    notified. Return the start time (monotonic) and the stats."""
    decoder = NotificationDecoder(net)
    addresses = [*(extra or []), *(t.ble_address for t in net.tags)]
    lock = threading.Lock()

    def sink(note: Notification) -> None:
        with lock:
            decoder.decode(note)

    types = {t.ble_address: t.address_type for t in net.tags if t.address_type}
    acq = Acquisition(open_adapter("gatttool"), addresses, sink, policy or WatchdogPolicy(), decoder.stats,
                      address_types=types)
    start = time.monotonic()
    acq.start()
    try:
        while not all(decoder.stats[t.ble_address].count for t in net.tags):
            if time.monotonic() - start > deadline_s:
                late = [a for a, s in decoder.stats.items() if not s.count]
                pytest.fail(f"not streaming {deadline_s} s after start: {late}")
            time.sleep(0.02)
    finally:
        acq.stop()
    return start, decoder.stats


@pytest.mark.parametrize("kernel", ["ebusy", "queue"])
@pytest.mark.parametrize(("n_tags", "within_s"), [(4, 8.0), (8, 16.0)])
def test_all_tags_stream_soon(emulated_ble, kernel: str, n_tags: int, within_s: float) -> None:  # noqa: ANN001
    net = tag_network(n_tags)
    emulated_ble.scenario(net, tag_positions(n_tags), kernel=kernel)
    start, stats = bring_up(net, within_s)
    firsts = sorted(s.first_t - start for s in stats.values())
    print(f"{n_tags} tags, {kernel}: all streaming {firsts[-1]:.2f} s after start")
    assert firsts[-1] < within_s
    assert all(s.reconnects == 0 for s in stats.values()), "a connect failed (EBUSY reached a tag?)"


@pytest.mark.parametrize("kernel", ["ebusy", "queue"])
def test_an_absent_tag_does_not_hold_up_the_others(emulated_ble, kernel: str) -> None:  # noqa: ANN001
    net = tag_network(4)
    emulated_ble.scenario(net, tag_positions(4), kernel=kernel)
    # how long the four take on this machine now, alone (about 1 s idle; a loaded machine's is longer)
    start, stats = bring_up(net, 60.0)
    alone = max(s.first_t for s in stats.values()) - start
    # the absent tag asks first; its attempt holds the adapter for one connect slot (3 s) at most, and
    # its retries queue behind the tags already waiting: a second slot held (or the 10 s connect
    # timeout) before the four are streaming exceeds the bound whenever the four alone take under 2.5 s
    slot = WatchdogPolicy().connect_slot_s
    start, stats = bring_up(net, 60.0, extra=[ABSENT])
    last = max(s.first_t for a, s in stats.items() if a != ABSENT) - start
    print(f"4 tags and an absent one, {kernel}: all present streaming {last:.2f} s after start ({alone:.2f} s alone)")
    assert last < slot + 2 * alone + 0.5
    assert stats[ABSENT].count == 0


def test_ebusy_is_recognised_at_once(emulated_ble, tmp_path: Path) -> None:  # noqa: ANN001
    """Another process's LE connect holds the adapter: EBUSY is an answer, not a 10 s timeout."""
    net = tag_network(1)
    emulated_ble.scenario(net, tag_positions(1), kernel="ebusy")
    transport = open_adapter("gatttool").transport(net.tags[0].ble_address)
    fd = os.open(tmp_path / "hci0.le-connect.lock", os.O_CREAT | os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        transport.backend.start(reset_on_start=False)
        t0 = time.monotonic()
        with pytest.raises(ConnectFailed) as err:
            transport.backend.connect(transport.address, timeout=10.0)
        assert err.value.busy and "Device or resource busy (16)" in str(err.value)
        assert time.monotonic() - t0 < 3.0  # an answer, not the 10 s timeout
        # the transport asks again every 50 ms within its attempt: connected soon after the other connect ends
        threading.Timer(1.0, fcntl.flock, (fd, fcntl.LOCK_UN)).start()
        t0 = time.monotonic()
        transport.connect(10.0)
        assert transport.connected and 0.9 < time.monotonic() - t0 < 6.0
    finally:
        os.close(fd)
        transport.close()


def test_address_types_named_in_the_network_file(emulated_ble, caplog) -> None:  # noqa: ANN001
    net = tag_network(2, {0: "random", 1: "public"})
    public = net.tags[1].ble_address
    emulated_ble.scenario(net, tag_positions(2), address_types={public: "public"})
    with caplog.at_level(logging.WARNING):
        bring_up(net, 10.0, policy=WatchdogPolicy(connect_slot_s=3.0))
    assert "address_type" not in caplog.text
    assert "Connection refused" not in caplog.text


def test_without_the_key_random_connects_and_public_after_one_warning(emulated_ble, caplog) -> None:  # noqa: ANN001
    net = tag_network(2)
    random_tag, public_tag = (t.ble_address for t in net.tags)
    emulated_ble.scenario(net, tag_positions(2), address_types={public_tag: "public"})
    with caplog.at_level(logging.WARNING):
        _, stats = bring_up(net, 10.0)
    warnings = [r.getMessage() for r in caplog.records if "address_type" in r.getMessage()]
    assert len(warnings) == 1 and public_tag in warnings[0] and 'address_type = "public"' in warnings[0]
    assert stats[public_tag].reconnects == 0 and stats[random_tag].reconnects == 0


def test_a_type_named_in_the_file_is_not_overridden(emulated_ble) -> None:  # noqa: ANN001
    net = tag_network(1)
    emulated_ble.scenario(net, tag_positions(1))  # the tag's address is random static
    adapter = open_adapter("gatttool")
    transport = adapter.transport(net.tags[0].ble_address)
    try:
        with pytest.raises(ConnectFailed) as err:
            transport.connect(5.0, "public")
        assert err.value.refused and "Connection refused (111)" in str(err.value)
        transport.connect(5.0, "random")
        assert transport.connected
    finally:
        transport.close()


def _drops(emulated_ble, tmp_path: Path, n_drops: int, interleave_p: float) -> tuple[list, list, int]:  # noqa: ANN001
    net = tag_network(1)
    addr = net.tags[0].ble_address
    log = tmp_path / "printed.log"
    emulated_ble.scenario(net, tag_positions(1), seed=11, rate_hz=200.0, connect_delay_s=0.002, print_log=str(log),
                          faults={addr: {"drop_every_s": [0.0, 0.03], "interleave_p": interleave_p}})
    transport = open_adapter("gatttool").transport(addr)
    got: list[bytes] = []
    try:
        for _ in range(n_drops):
            transport.connect(5.0)
            transport.subscribe(dwm.LOCATION_DATA_UUID, lambda v, _t, _w: got.append(v))
            deadline = time.monotonic() + 5.0
            while transport.connected:
                assert time.monotonic() < deadline, "the emulator did not drop the link"
                time.sleep(0.002)
    finally:
        transport.close()
    lines = log.read_text().splitlines()
    printed = [bytes.fromhex(line.split()[1]) for line in lines if not line.startswith("-")]
    together = sum(line == "- drop with a notification" for line in lines)
    return got, printed, together


def test_no_printed_notification_is_lost_across_200_drops(emulated_ble, tmp_path: Path) -> None:  # noqa: ANN001
    got, printed, together = _drops(emulated_ble, tmp_path, 200, 0.6)
    assert together >= 10  # drops that shared a write (so a read) with a notification; fewer on a loaded machine
    assert len(printed) > 200
    assert got == printed


@pytest.mark.soak
def test_no_printed_notification_is_lost_across_3000_drops(emulated_ble, tmp_path: Path) -> None:  # noqa: ANN001
    got, printed, together = _drops(emulated_ble, tmp_path, 3000, 0.3)
    assert together >= 300 and got == printed


def test_connect_slot_serves_in_arrival_order() -> None:
    from uwb2mav.ble.transports.base import ConnectSlot

    slot, order, inside = ConnectSlot(), [], []

    def take(k: int) -> None:
        with slot:
            inside.append(k)
            assert len(inside) == 1  # one connect in flight
            order.append(k)
            time.sleep(0.01)
            inside.remove(k)

    with slot:  # hold it while five more queue up, one after another
        threads = []
        for k in range(5):
            threads.append(threading.Thread(target=take, args=(k,)))
            threads[-1].start()
            deadline = time.monotonic() + 5
            while slot.waiting < k + 1:
                assert time.monotonic() < deadline
                time.sleep(0.001)
    for t in threads:
        t.join(5)
    assert order == [0, 1, 2, 3, 4]


def test_backoff_waits_are_jittered_within_half_either_side() -> None:
    from uwb2mav.ble.acquisition import TagSupervisor

    policy = WatchdogPolicy()
    from bumble.link import LocalLink

    adapter = open_adapter("bumble", link=LocalLink())
    try:
        a, b = (TagSupervisor(adapter.transport(addr), lambda n: None, policy, TagStats(addr), seed=seed)
                for addr, seed in (("D0:00:00:00:01:00", 1), ("D0:00:00:00:01:01", 2)))
        waits_a = [a._wait(2.0) for _ in range(200)]
        waits_b = [b._wait(2.0) for _ in range(200)]
    finally:
        adapter.close()
    assert all(1.0 <= w <= 3.0 for w in waits_a + waits_b)
    assert min(waits_a) < 1.2 and max(waits_a) > 2.8  # spread over the whole band
    assert sum(abs(x - y) > 0.1 for x, y in zip(waits_a, waits_b, strict=True)) > 150  # tags do not retry together
