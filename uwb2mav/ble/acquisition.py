"""Live acquisition from several tags: connect, subscribe, watchdog, reconnect.

Each tag has its own supervisor thread, so a tag that stalls or drops never holds up the
others. A stream silent for ``stall_timeout_s`` is resubscribed once; still silent after
another ``stall_timeout_s``, the tag is disconnected and reconnected with exponential
backoff. Every gap is logged and counted in the tag's TagStats.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from uwb2mav.ble.dwm1001 import LOCATION_DATA_UUID
from uwb2mav.ble.transports.base import Adapter, Transport
from uwb2mav.errors import TransportError
from uwb2mav.ranges import Notification
from uwb2mav.stats import TagStats

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class WatchdogPolicy:
    """Timings of the stall watchdog and reconnection, seconds."""

    stall_timeout_s: float = 1.0
    connect_timeout_s: float = 10.0
    backoff_initial_s: float = 0.5
    backoff_max_s: float = 10.0
    mtu: int = 247
    """ATT MTU to request after connecting (0: keep the default)."""


class TagSupervisor:
    """Keeps one tag streaming Location Data into ``sink``."""

    def __init__(
        self,
        transport: Transport,
        sink: Callable[[Notification], None],
        policy: WatchdogPolicy,
        stats: TagStats,
        on_connect: Callable[[Transport], None] | None = None,
    ) -> None:
        self.transport = transport
        self._on_connect = on_connect
        self.address = transport.address
        self._sink = sink
        self.policy = policy
        self.stats = stats
        self.mtu: int | None = None
        self.state = "idle"
        self._last_rx = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"tag-{self.address}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=self.policy.connect_timeout_s + 5)
        self.transport.close()

    def _on_notification(self, payload: bytes, t_mono: float, t_wall: float) -> None:
        self._last_rx = t_mono
        self._sink(Notification(t_mono, t_wall, self.address, payload))

    def _connect_and_subscribe(self) -> None:
        self.state = "connecting"
        self.transport.connect(self.policy.connect_timeout_s)
        if self.policy.mtu:
            self.mtu = self.transport.request_mtu(self.policy.mtu)
        if self._on_connect is not None:
            self._on_connect(self.transport)
        self._last_rx = time.monotonic()
        self.transport.subscribe(LOCATION_DATA_UUID, self._on_notification)
        self._last_rx = time.monotonic()
        self.state = "streaming"
        log.info("tag %s: streaming (MTU %s)", self.address, self.mtu or "default")

    def _run(self) -> None:
        backoff = self.policy.backoff_initial_s
        first = True
        while not self._stop.is_set():
            try:
                if not first:
                    self.stats.reconnects += 1
                self._connect_and_subscribe()
                backoff = self.policy.backoff_initial_s
                first = False
                self._watch()
            except TransportError as exc:
                first = False
                self.state = "backoff"
                log.warning("tag %s: %s; retrying in %.1f s", self.address, exc, backoff)
                self.transport.disconnect()
                if self._stop.wait(backoff):
                    break
                backoff = min(backoff * 2, self.policy.backoff_max_s)
        self.state = "stopped"

    def _silent_for(self) -> float:
        return time.monotonic() - self._last_rx

    def _watch(self) -> None:
        """Return (to reconnect) when the stream stays silent after one resubscription."""
        timeout = self.policy.stall_timeout_s
        resubscribed = False
        while not self._stop.wait(min(0.05, timeout / 4)):
            if not self.transport.connected:
                log.warning("tag %s: link lost; reconnecting", self.address)
                return
            silent = self._silent_for()
            if silent < timeout:
                resubscribed = False
                continue
            if not resubscribed:
                log.warning("tag %s: no notification for %.1f s; resubscribing", self.address, silent)
                self.state = "resubscribing"
                resubscribed = True
                self.transport.resubscribe(LOCATION_DATA_UUID)
                self._last_rx = time.monotonic()
                self.state = "streaming"
                continue
            log.warning("tag %s: still silent after resubscribing; reconnecting", self.address)
            self.transport.disconnect()
            return


class Acquisition:
    """Streams Location Data notifications of ``addresses`` from one adapter into ``sink``."""

    def __init__(
        self,
        adapter: Adapter,
        addresses: list[str],
        sink: Callable[[Notification], None],
        policy: WatchdogPolicy | None = None,
        stats: dict[str, TagStats] | None = None,
        on_connect: Callable[[Transport], None] | None = None,
    ) -> None:
        self.adapter = adapter
        self.policy = policy or WatchdogPolicy()
        stats = stats if stats is not None else {}
        self.supervisors = [
            TagSupervisor(
                adapter.transport(a), sink, self.policy, stats.setdefault(a.upper(), TagStats(a.upper())),
                on_connect,
            )
            for a in addresses
        ]

    def start(self) -> None:
        for sup in self.supervisors:
            sup.start()

    def stop(self) -> None:
        for sup in self.supervisors:
            sup._stop.set()
        for sup in self.supervisors:
            sup.stop()
        self.adapter.close()

    def __enter__(self) -> Acquisition:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
