"""Live acquisition from several tags: connect, subscribe, watchdog, reconnect.

Each tag has its own supervisor thread, so a tag that stalls or drops never holds up the
others. A stream silent for ``stall_timeout_s`` is resubscribed once; still silent
``stall_timeout_s`` after the resubscription, the tag is disconnected and reconnected.
Failed connects back off exponentially with jitter (so that tags failing together do not
retry together). The adapter serves one LE connect at a time; while other tags wait for
it, one attempt holds it at most ``connect_slot_s``, so an absent tag cannot keep the
present ones waiting. A missing program or dongle (AdapterUnavailable) stops the whole
acquisition: ``fatal`` holds the error. Every gap, resubscription and reconnection is
logged and counted in the tag's TagStats.
"""

from __future__ import annotations

import logging
import random
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from uwb2mav.ble.dwm1001 import LOCATION_DATA_UUID
from uwb2mav.ble.transports.base import Adapter, AdapterUnavailable, ConnectFailed, Transport
from uwb2mav.errors import TransportError
from uwb2mav.ranges import Notification
from uwb2mav.stats import TagStats

log = logging.getLogger(__name__)

ADDRESS_TYPE_KEY = "address_type"
"""The network file's key (on a tag's ``[[nodes.devices]]``) that names its BLE address type."""


@dataclass(frozen=True)
class WatchdogPolicy:
    """Timings of the stall watchdog and reconnection, seconds."""

    stall_timeout_s: float = 1.0
    connect_timeout_s: float = 10.0
    connect_slot_s: float = 3.0
    """Longest one connect attempt holds the adapter when several tags share it."""
    backoff_initial_s: float = 0.5
    backoff_max_s: float = 10.0
    backoff_jitter: float = 0.5
    """Each backoff wait is drawn uniformly within +-jitter of its nominal value (fraction)."""
    mtu: int = 247
    """ATT MTU to request after connecting (0: keep the default)."""


class TagSupervisor:
    """Keeps one tag streaming Location Data into ``sink``.

    ``address_type`` None means not set in the network file: connect as "random" (DWM1001
    modules use random static addresses) and, if the tag refuses, try "public" once.
    """

    def __init__(
        self,
        transport: Transport,
        sink: Callable[[Notification], None],
        policy: WatchdogPolicy,
        stats: TagStats,
        on_connect: Callable[[Transport], None] | None = None,
        address_type: str | None = None,
        on_fatal: Callable[[Exception], None] | None = None,
        seed: int | None = None,
    ) -> None:
        self.transport = transport
        self._on_connect = on_connect
        self._on_fatal = on_fatal
        self.address = transport.address
        self._sink = sink
        self.policy = policy
        self.stats = stats
        self.address_type = address_type or "random"
        self._type_from_file = address_type is not None
        self._fallback_tried = False
        self.connect_timeout_s = policy.connect_timeout_s
        self.mtu: int | None = None
        self.state = "idle"
        self.fatal: Exception | None = None
        self._last_rx = 0.0
        self._rng = random.Random(seed if seed is not None else hash(self.address))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"tag-{self.address}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=self.connect_timeout_s + 5)
        self.transport.close()

    def _on_notification(self, payload: bytes, t_mono: float, t_wall: float) -> None:
        self._last_rx = t_mono
        self._sink(Notification(t_mono, t_wall, self.address, payload))

    def _connect(self) -> None:
        try:
            self.transport.connect(self.connect_timeout_s, self.address_type)
            return
        except ConnectFailed as exc:
            if not exc.refused or self._type_from_file or self._fallback_tried:
                raise
            first = exc
        self._fallback_tried = True
        other = "public" if self.address_type == "random" else "random"
        try:
            self.transport.connect(self.connect_timeout_s, other)
        except TransportError:
            raise first from None
        log.warning('tag %s: refused a %s-address connect and accepted a %s one; set %s = "%s" on this tag '
                    "in the network file", self.address, self.address_type, other, ADDRESS_TYPE_KEY, other)
        self.address_type = other

    def _connect_and_subscribe(self) -> None:
        self.state = "connecting"
        self._connect()
        if self.policy.mtu:
            self.mtu = self.transport.request_mtu(self.policy.mtu)
        if self._on_connect is not None:
            self._on_connect(self.transport)
        self._last_rx = time.monotonic()
        self.transport.subscribe(LOCATION_DATA_UUID, self._on_notification)
        self._last_rx = time.monotonic()
        self.state = "streaming"
        self.stats.event("streaming")
        log.info("tag %s: streaming (MTU %s)", self.address, self.mtu or "default")

    def _wait(self, backoff: float) -> float:
        j = self.policy.backoff_jitter
        return backoff * (1.0 + j * (2.0 * self._rng.random() - 1.0))

    def _run(self) -> None:
        backoff = self.policy.backoff_initial_s
        first = True
        while not self._stop.is_set():
            try:
                if not first:
                    self.stats.reconnects += 1
                    self.stats.event("reconnect")
                self._connect_and_subscribe()
                backoff = self.policy.backoff_initial_s
                first = False
                self._watch()
            except AdapterUnavailable as exc:
                self.fatal = exc
                self.state = "failed"
                log.error("tag %s: %s", self.address, exc)
                if self._on_fatal is not None:
                    self._on_fatal(exc)
                break
            except TransportError as exc:
                first = False
                self.state = "backoff"
                wait = self._wait(backoff)
                log.warning("tag %s: %s; retrying in %.1f s", self.address, exc, wait)
                self.transport.disconnect()
                if self._stop.wait(wait):
                    break
                backoff = min(backoff * 2, self.policy.backoff_max_s)
        if self.state != "failed":
            self.state = "stopped"

    def _watch(self) -> None:
        """Return (to reconnect) when the link is lost, or the stream stays silent after one resubscription."""
        timeout = self.policy.stall_timeout_s
        resubscribed_at: float | None = None
        while not self._stop.wait(min(0.05, timeout / 4)):
            if not self.transport.connected:
                log.warning("tag %s: link lost; reconnecting", self.address)
                return
            now = time.monotonic()
            silent = now - self._last_rx
            if silent < timeout:
                resubscribed_at = None
                continue
            if resubscribed_at is None:
                log.warning("tag %s: no notification for %.1f s; resubscribing", self.address, silent)
                self.state = "resubscribing"
                self.stats.resubscribes += 1
                self.stats.event("resubscribe")
                self.transport.resubscribe(LOCATION_DATA_UUID)
                resubscribed_at = time.monotonic()
                self.state = "streaming"
                continue
            if now - resubscribed_at >= timeout:
                log.warning("tag %s: still silent %.1f s after resubscribing; reconnecting",
                            self.address, now - resubscribed_at)
                self.transport.disconnect()
                return


class Acquisition:
    """Streams Location Data notifications of ``addresses`` from one adapter into ``sink``.

    ``address_types`` maps a BLE address to the type its network file names (absent: not set).
    """

    def __init__(
        self,
        adapter: Adapter,
        addresses: list[str],
        sink: Callable[[Notification], None],
        policy: WatchdogPolicy | None = None,
        stats: dict[str, TagStats] | None = None,
        on_connect: Callable[[Transport], None] | None = None,
        address_types: dict[str, str] | None = None,
    ) -> None:
        self.adapter = adapter
        self.policy = policy or WatchdogPolicy()
        stats = stats if stats is not None else {}
        types = {k.upper(): v for k, v in (address_types or {}).items()}
        self.fatal: Exception | None = None
        self.supervisors = [
            TagSupervisor(
                adapter.transport(a), sink, self.policy, stats.setdefault(a.upper(), TagStats(a.upper())),
                on_connect, types.get(a.upper()), self._failed,
            )
            for a in addresses
        ]
        if len(self.supervisors) > 1:
            for sup in self.supervisors:
                sup.connect_timeout_s = min(self.policy.connect_timeout_s, self.policy.connect_slot_s)

    def _failed(self, exc: Exception) -> None:
        if self.fatal is None:
            self.fatal = exc
        for sup in self.supervisors:
            sup._stop.set()

    def start(self) -> None:
        for sup in self.supervisors:
            sup.start()

    def stop(self) -> None:
        for sup in self.supervisors:
            sup._stop.set()
        closers = [threading.Thread(target=sup.stop, daemon=True) for sup in self.supervisors]
        for t in closers:
            t.start()
        for t in closers:
            t.join(self.policy.connect_timeout_s + 10)
        self.adapter.close()

    def __enter__(self) -> Acquisition:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
