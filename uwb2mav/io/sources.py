"""Range sources: one contract over live BLE, recordings, CSV range logs and plug-ins.

A source is opened from a spec, pyserial-style::

    ble://gatttool?hci=hci0&reset=1     live tags through pygatt's GATTTool backend
    ble://bgapi?port=/dev/ttyACM0       live tags through a BGAPI dongle
    ble://bumble?transport=usb:0        live tags through bumble's own stack on a USB dongle
    replay://session.jsonl?speed=max    a recording (speed: 1 = real time, N, or max)
    csv://ranges.csv                    a range log (t,tag,anchor,distance_m,quality)
    sim://...                           registered by the sitl package (entry point)

Every source yields batches of Range; notification-based sources decode with the
project's codec and can tap raw notifications into a recorder.
"""

from __future__ import annotations

import csv
import queue
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

from uwb2mav.ble.acquisition import Acquisition, WatchdogPolicy
from uwb2mav.ble.decoding import NotificationDecoder
from uwb2mav.ble.dwm1001 import LOCATION_DATA_MODE_UUID, LocationDataMode, encode_location_data_mode
from uwb2mav.ble.transports import Adapter, Transport, open_adapter
from uwb2mav.errors import ConfigError, RecordingError
from uwb2mav.io.recording import RecordingReader
from uwb2mav.network import Network
from uwb2mav.ranges import Notification, Range
from uwb2mav.stats import TagStats

RANGE_LOG_HEADER = ("t", "tag", "anchor", "distance_m", "quality")


class RangeSource(ABC):
    """Public contract: ``recv`` returns the next batch of ranges.

    ``recv`` returns a list (possibly empty when ``timeout_s`` passed with nothing) or None
    once the source is exhausted. Subclasses implement ``_recv_internal``.
    """

    network: Network

    def recv(self, timeout_s: float | None = None) -> list[Range] | None:
        return self._recv_internal(timeout_s)

    @abstractmethod
    def _recv_internal(self, timeout_s: float | None) -> list[Range] | None: ...

    @property
    def tag_stats(self) -> dict[str, TagStats]:
        return {}

    def close(self) -> None:
        """Stop acquisition and release resources."""

    def __iter__(self) -> Iterator[list[Range]]:
        while (batch := self.recv(None)) is not None:
            yield batch

    def __enter__(self) -> RangeSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class NotificationSource(ABC):
    """Raw Location Data notifications: live, replayed or simulated."""

    @abstractmethod
    def recv(self, timeout_s: float | None) -> Notification | None | bool:
        """The next notification; False when nothing arrived in time; None when exhausted."""

    def start(self) -> None:
        """Begin producing (connect to devices, start simulation)."""

    def close(self) -> None: ...

    @property
    def reconnects(self) -> dict[str, int]:
        return {}


class DecodedSource(RangeSource):
    """Ranges decoded from a NotificationSource, optionally teeing raw notifications."""

    def __init__(
        self,
        notes: NotificationSource,
        network: Network,
        tap: Callable[[Notification], None] | None = None,
        decoder: NotificationDecoder | None = None,
    ) -> None:
        self.notes = notes
        self.network = network
        self.decoder = decoder or NotificationDecoder(network)
        self._tap = tap
        self._started = False

    @property
    def tag_stats(self) -> dict[str, TagStats]:
        return self.decoder.stats

    def _recv_internal(self, timeout_s: float | None) -> list[Range] | None:
        if not self._started:
            self._started = True
            self.notes.start()
        note = self.notes.recv(timeout_s)
        if note is None:
            return None
        if note is False:
            return []
        if self._tap is not None:
            self._tap(note)
        return self.decoder.decode(note)

    def close(self) -> None:
        self.notes.close()


class LiveNotifications(NotificationSource):
    """Notifications of every tag of ``network``, through an Acquisition on one adapter.

    Each tag is connected with the ``address_type`` its network file names (default random,
    with one fallback to public). ``recv`` raises the acquisition's fatal error (a missing
    program or dongle) instead of waiting for notifications that cannot come.
    """

    def __init__(self, network: Network, backend: str = "gatttool", policy: WatchdogPolicy | None = None,
                 stats: dict[str, TagStats] | None = None, set_mode: LocationDataMode | None = None,
                 adapter: Adapter | None = None, **adapter_options: Any) -> None:
        self._queue: queue.SimpleQueue[Notification] = queue.SimpleQueue()
        self._adapter = adapter if adapter is not None else open_adapter(backend, **adapter_options)
        addresses = [t.ble_address for t in network.tags if t.ble_address]
        types = {t.ble_address: t.address_type for t in network.tags if t.ble_address and t.address_type}
        on_connect = None
        if set_mode is not None:
            value = encode_location_data_mode(set_mode)

            def on_connect(transport: Transport) -> None:
                transport.write(LOCATION_DATA_MODE_UUID, value)

        self.acquisition = Acquisition(self._adapter, addresses, self._queue.put, policy, stats, on_connect, types)

    def start(self) -> None:
        self.acquisition.start()

    def recv(self, timeout_s: float | None) -> Notification | bool:
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            if self.acquisition.fatal is not None and self._queue.empty():
                raise self.acquisition.fatal
            wait = 0.2 if deadline is None else min(0.2, max(0.0, deadline - time.monotonic()))
            try:
                return self._queue.get(timeout=wait)
            except queue.Empty:
                if deadline is not None and time.monotonic() >= deadline:
                    return False

    def close(self) -> None:
        self.acquisition.stop()


class Pacer:
    """Sleeps so that events stamped on a recording's clock come out at ``speed`` x real time.

    ``speed`` None means as fast as possible.
    """

    def __init__(self, speed: float | None) -> None:
        if speed is not None and speed <= 0:
            raise ValueError("speed must be positive, or None for as fast as possible")
        self.speed = speed
        self._t0_rec: float | None = None
        self._t0_mono = 0.0

    def wait_until(self, t_rec: float) -> None:
        if self.speed is None:
            return
        if self._t0_rec is None:
            self._t0_rec, self._t0_mono = t_rec, time.monotonic()
            return
        due = self._t0_mono + (t_rec - self._t0_rec) / self.speed
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)


class RecordedNotifications(NotificationSource):
    """Notifications of a recording, paced by a Pacer; times stay on the recording's clock."""

    def __init__(self, path: str | Path, speed: float | None = None, strict: bool = False) -> None:
        self.reader = RecordingReader(Path(path), strict=strict)
        self._iter = iter(self.reader)
        self._pacer = Pacer(speed)

    def recv(self, timeout_s: float | None) -> Notification | None:
        note = next(self._iter, None)
        if note is not None:
            self._pacer.wait_until(note.t_mono)
        return note


def parse_address(text: str, where: str) -> int:
    try:
        value = int(text, 16) if text.lower().startswith("0x") else int(text)
    except ValueError:
        raise RecordingError(f"{where}: expected a UWB address like 0x1a2b, got {text!r}") from None
    if not 0 <= value <= 0xFFFF:
        raise RecordingError(f"{where}: UWB address {text!r} outside 0x0000..0xffff")
    return value


class CsvRangeSource(RangeSource):
    """A range log: ``t,tag,anchor,distance_m,quality``, one range per line."""

    def __init__(self, path: str | Path, network: Network, speed: float | None = None) -> None:
        self.path = Path(path)
        self.network = network
        self._pacer = Pacer(speed)
        self._rows = self._read()

    def _read(self) -> Iterator[Range]:
        try:
            fh = self.path.open(newline="", encoding="utf-8")
        except FileNotFoundError:
            raise RecordingError(f"{self.path}: no such range log") from None
        with fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            if header is None or tuple(h.strip() for h in header) != RANGE_LOG_HEADER:
                raise RecordingError(f"{self.path}:1: expected the header {','.join(RANGE_LOG_HEADER)}")
            for row in reader:
                where = f"{self.path}:{reader.line_num}"
                if len(row) != 5:
                    raise RecordingError(f"{where}: expected 5 fields, got {len(row)}")
                try:
                    t, dist, quality = float(row[0]), float(row[3]), int(row[4])
                except ValueError as exc:
                    raise RecordingError(f"{where}: expected numbers in t, distance_m, quality ({exc})") from None
                yield Range(t, parse_address(row[1], where), parse_address(row[2], where), dist, quality)

    def _recv_internal(self, timeout_s: float | None) -> list[Range] | None:
        rng = next(self._rows, None)
        if rng is None:
            return None
        self._pacer.wait_until(rng.t)
        return [rng]


def write_range_log(path: str | Path, ranges: Iterator[Range] | list[Range]) -> int:
    """Write ranges as a CSV range log; return how many were written."""
    n = 0
    with Path(path).open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(RANGE_LOG_HEADER)
        for r in ranges:
            w.writerow([f"{r.t:.6f}", f"0x{r.tag:04x}", f"0x{r.anchor:04x}", f"{r.distance_m:.3f}", r.quality])
            n += 1
    return n


def _speed(value: str) -> float | None:
    if value == "max":
        return None
    try:
        speed = float(value)
    except ValueError:
        speed = 0.0
    if speed <= 0:
        raise ConfigError("<source>", "speed", f"a positive number or 'max', got {value!r}")
    return speed


def open_source(
    spec: str,
    network: Network,
    tap: Callable[[Notification], None] | None = None,
    policy: WatchdogPolicy | None = None,
    set_mode: LocationDataMode | None = None,
) -> RangeSource:
    """Open the range source named by ``spec`` (see the module docstring)."""
    parts = urlsplit(spec)
    query = {k: v[-1] for k, v in parse_qs(parts.query).items()}
    scheme = parts.scheme
    if scheme == "ble":
        backend = parts.netloc or "gatttool"
        options: dict[str, Any] = {}
        if backend == "gatttool":
            options["hci_device"] = query.get("hci", "hci0")
            options["reset_adapter"] = query.get("reset", "0") in ("1", "true", "yes")
        elif backend == "bgapi":
            options["serial_port"] = query.get("port")
        elif backend == "bumble":
            options["transport"] = query.get("transport", "usb:0")
        decoder = NotificationDecoder(network)
        notes = LiveNotifications(network, backend, policy, decoder.stats, set_mode, **options)
        return DecodedSource(notes, network, tap, decoder)
    if scheme == "replay":
        path = parts.netloc + parts.path
        return DecodedSource(RecordedNotifications(path, _speed(query.get("speed", "max"))), network, tap)
    if scheme == "csv":
        return CsvRangeSource(parts.netloc + parts.path, network, _speed(query.get("speed", "max")))
    for ep in entry_points(group="uwb2mav.sources"):
        if ep.name == scheme:
            return ep.load()(spec, network, tap, policy)  # type: ignore[no-any-return]
    raise ConfigError("<source>", "source",
                      f"a spec starting ble://, replay://, csv:// or a plug-in scheme, got {spec!r}")
