"""The bumble path: simulated DWM1001 peripherals on a LocalLink read by the bumble
transport with the real acquisition and decoder, all in this process.

1. CPU share at 10 Hz per tag for 4, 8 and 16 tags: process CPU time over wall time while
   streaming (it includes the simulated peripherals' side of the stack, so it overstates
   the receiving side). Target: 16 tags under 20 % of a core.
2. Sustained notifications per second with 16 tags asked for 100 Hz each, against the
   decoder alone on the same payloads in the same run (the ratio is the stack's cost).
"""

from __future__ import annotations

import logging
import time

from benchmarks.timing import best_of
from sitl.bumble_source import BumbleWorld
from sitl.dwm_network import static_positions
from sitl.layouts import layout
from sitl.networks import compound_network
from uwb2mav.ble.acquisition import Acquisition, WatchdogPolicy
from uwb2mav.ble.decoding import NotificationDecoder
from uwb2mav.ble.dwm1001 import decode_location_data


def run(n_tags: int, rate_hz: float, seconds: float) -> tuple[float, float, list[bytes]]:
    net = compound_network(n_tags)
    world = BumbleWorld(net, static_positions(layout("circle", n_tags, 3.0)), seed=1, rate_hz=rate_hz)
    decoder = NotificationDecoder(net)
    payloads: list[bytes] = []

    def sink(note) -> None:  # noqa: ANN001
        payloads.append(note.payload)
        decoder.decode(note)

    acq = Acquisition(world.adapter, [t.ble_address for t in net.tags], sink, WatchdogPolicy(), decoder.stats)
    acq.start()
    deadline = time.monotonic() + 20
    while any(s.count == 0 for s in decoder.stats.values()) and time.monotonic() < deadline:
        time.sleep(0.05)
    count0, cpu0, wall0 = len(payloads), time.process_time(), time.monotonic()
    time.sleep(seconds)
    count, cpu, wall = len(payloads) - count0, time.process_time() - cpu0, time.monotonic() - wall0
    acq.stop()
    world.close()
    return count / wall, cpu / wall, payloads


def main() -> None:
    logging.getLogger("bumble").setLevel(logging.ERROR)  # teardown chatter of the simulated links
    print(f"{'tags':>5} {'notifications/s':>16} {'CPU % of a core':>16}")
    for n in (4, 8, 16):
        rate, share, _ = run(n, 10.0, 5.0)
        note = "   (target < 20 %)" if n == 16 else ""
        print(f"{n:>5} {rate:16.1f} {100 * share:16.1f}{note}")
    rate, share, payloads = run(16, 100.0, 5.0)
    decode = best_of(lambda: [decode_location_data(p) for p in payloads], repeat=3) / max(len(payloads), 1)
    print(f"16 tags asked for 100 Hz: {rate:.0f} notifications/s sustained at {100 * share:.0f} % CPU; "
          f"{1e6 * share / rate:.0f} us of CPU per notification against {1e6 * decode:.1f} us to decode one "
          f"({share / rate / decode:.0f}x)")


if __name__ == "__main__":
    main()
