"""``simble://`` source: simulated DWM1001 peripherals on a bumble LocalLink, read through
the real bumble transport, acquisition and watchdog.

Spec: ``simble://LAYOUT?seed=1&size=3&mode=distances&refuse_mtu=0``. Registered under
the ``uwb2mav.sources`` entry-point group.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from urllib.parse import parse_qs, urlsplit

import numpy as np

from uwb2mav.ble.acquisition import WatchdogPolicy
from uwb2mav.ble.decoding import NotificationDecoder
from uwb2mav.ble.dwm1001 import LocationDataMode
from uwb2mav.ble.transports.bumble import BumbleAdapter
from uwb2mav.io.sources import DecodedSource, LiveNotifications
from uwb2mav.network import Network
from uwb2mav.ranges import Notification

from .bumble_peripheral import DwmPeripheral
from .dwm_network import ErrorModel, PositionsFn, SimulatedTag, static_positions
from .layouts import layout


class BumbleWorld:
    """A LocalLink, one simulated peripheral per tag, and the adapter that reads them."""

    def __init__(self, network: Network, positions: PositionsFn, errors: ErrorModel | None = None, seed: int = 0,
                 mode: LocationDataMode = LocationDataMode.DISTANCES, rate_hz: float = 10.0) -> None:
        from bumble.link import LocalLink

        self.link = LocalLink()
        self.adapter = BumbleAdapter(link=self.link)
        self.peripherals: dict[str | None, DwmPeripheral] = {}

        async def start_all() -> None:  # bumble controllers belong to the loop they are made on
            for tag in network.tags:
                sim = SimulatedTag(network, tag, positions, errors or ErrorModel(), seed, rate_hz=rate_hz, mode=mode,
                                   mtu=517)
                self.peripherals[tag.ble_address] = DwmPeripheral(self.link, sim)
                await self.peripherals[tag.ble_address].start()

        self.adapter.run(start_all())

    def later(self, delay_s: float, action: Callable[[DwmPeripheral], object], address: str) -> None:
        """Apply a fault to one peripheral ``delay_s`` seconds after its first notification to a
        central (on the bumble loop), as the emulated gatttool counts its faults from the
        subscription: a fault timed from now would miss a connection that a busy machine makes late."""
        peripheral = self.peripherals[address]

        async def fire() -> None:
            while not peripheral.notified:
                await asyncio.sleep(0.01)
            await asyncio.sleep(delay_s)
            result = action(peripheral)
            if asyncio.iscoroutine(result):
                await result

        asyncio.run_coroutine_threadsafe(fire(), self.adapter.loop)

    def close(self) -> None:
        """Stop the peripherals and the adapter (an Acquisition may have closed it already)."""
        if self.adapter.closed:
            return

        async def stop_all() -> None:
            for p in self.peripherals.values():
                await p.stop()

        try:
            self.adapter.run(stop_all(), 5.0)
        finally:
            self.adapter.close()


def open_simble_source(spec: str, network: Network, tap: Callable[[Notification], None] | None = None,
                       policy: WatchdogPolicy | None = None) -> DecodedSource:
    parts = urlsplit(spec)
    query = {k: v[-1] for k, v in parse_qs(parts.query).items()}
    seed = int(query.get("seed", "0"))
    xy = layout(parts.netloc or "square", network.n_nodes, float(query.get("size", "3")), seed)
    mode = LocationDataMode[query.get("mode", "distances").upper()]
    world = BumbleWorld(network, static_positions(np.asarray(xy)), seed=seed, mode=mode)
    if query.get("refuse_mtu", "0") in ("1", "true"):
        for p in world.peripherals.values():
            p.refuse_mtu()
    decoder = NotificationDecoder(network)
    notes = LiveNotifications(network, policy=policy, stats=decoder.stats, adapter=world.adapter)
    source = DecodedSource(notes, network, tap, decoder)
    closer = source.close

    def close() -> None:
        closer()
        world.close()

    source.close = close  # type: ignore[method-assign]
    return source
