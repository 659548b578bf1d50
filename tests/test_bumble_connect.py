"""A connect that gets no answer on the bumble transport: the controller cancels it as the Core
spec has it, and the adapter goes on serving the other tags."""

from __future__ import annotations

import time

import numpy as np
import pytest

from sitl.bumble_source import BumbleWorld
from sitl.dwm_network import static_positions
from uwb2mav.ble.acquisition import Acquisition, WatchdogPolicy
from uwb2mav.ble.decoding import NotificationDecoder
from uwb2mav.errors import TransportError
from uwb2mav.ranges import Notification

from .conftest import two_tag_network, wait_until

TRUTH = np.array([[0.0, 0.0], [4.0, 0.0], [1.0, 3.0], [3.5, 2.5]])
PRESENT, ABSENT = "D0:00:00:00:00:02", "D0:00:00:00:00:09"


@pytest.fixture
def world():  # noqa: ANN201
    w = BumbleWorld(two_tag_network(), static_positions(TRUTH), seed=1)
    yield w
    w.close()


def test_an_unanswered_connect_ends_at_its_timeout_and_frees_the_controller(world: BumbleWorld) -> None:
    absent = world.adapter.transport(ABSENT)
    t0 = time.monotonic()
    with pytest.raises(TransportError, match="no answer within 1 s"):
        absent.connect(timeout_s=1.0)
    took = time.monotonic() - t0
    assert 1.0 <= took < 4.0  # not the 2 x timeout + 5 s of the adapter's own guard
    present = world.adapter.transport(PRESENT)
    present.connect(timeout_s=5.0)  # refused with Command Disallowed while the first stayed pending
    assert present.connected
    present.disconnect()


def test_a_tag_that_never_answers_leaves_the_others_streaming_and_reconnecting(world: BumbleWorld) -> None:
    net = two_tag_network()
    decoder = NotificationDecoder(net)

    def sink(note: Notification) -> None:
        decoder.decode(note)

    policy = WatchdogPolicy(stall_timeout_s=0.5, connect_timeout_s=1.0, backoff_initial_s=0.2)
    acq = Acquisition(world.adapter, [ABSENT, PRESENT], sink, policy, decoder.stats)
    acq.start()
    try:
        assert wait_until(lambda: decoder.stats[PRESENT].count >= 10, 60.0), decoder.stats[PRESENT]
        world.later(0.0, lambda p: p.disconnect(), PRESENT)
        assert wait_until(lambda: decoder.stats[PRESENT].reconnects >= 1, 60.0), decoder.stats[PRESENT].events
        count = decoder.stats[PRESENT].count
        assert wait_until(lambda: decoder.stats[PRESENT].count >= count + 10, 60.0), decoder.stats[PRESENT].events
    finally:
        acq.stop()
    assert decoder.stats[ABSENT].count == 0
