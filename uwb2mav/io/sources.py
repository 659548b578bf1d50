"""Range sources: one contract over live BLE, recordings, CSV range logs and plug-ins.

A source is opened from a spec, pyserial-style::

    ble://gatttool?hci=hci0&reset=1     live tags through pygatt's GATTTool backend
    ble://bgapi?port=/dev/ttyACM0       live tags through a BGAPI dongle
    ble://bumble?transport=usb:0        live tags through bumble's own stack on a USB dongle
    replay://session.jsonl?speed=max    a recording (speed: 1 = real time, N, or max)
    csv://ranges.csv                    a range log (t,tag,anchor,distance_m,quality)
    sim://..., simble://...             registered by the sitl package (entry points)

``replay://`` and ``csv://`` read gzip-compressed files too and take ``strict=1`` (the first bad
record is fatal) and ``max_line=N`` (bytes); bad records follow ``uwb2mav.io.baddata``.

Every source yields batches of Range; notification-based sources decode with the
project's codec and can tap raw notifications into a recorder.
"""

from __future__ import annotations

import csv
import math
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
from uwb2mav.io.baddata import DEFAULTS, BadData, TimeOrder, excerpt, open_binary, read_lines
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


MAX_WAIT_S = 0.25
"""Longest single sleep of a paced source (so stop requests are seen within 0.5 s)."""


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

    def wait_until(self, t_rec: float, timeout_s: float | None = None) -> bool:
        """Sleep until ``t_rec`` is due, but at most ``timeout_s`` (None: ``MAX_WAIT_S``); True when due.

        Waits are bounded so that the caller's loop sees Ctrl-C/SIGTERM within half a second
        whatever the speed.
        """
        if self.speed is None:
            return True
        if self._t0_rec is None:
            self._t0_rec, self._t0_mono = t_rec, time.monotonic()
            return True
        due = self._t0_mono + (t_rec - self._t0_rec) / self.speed
        delay = due - time.monotonic()
        if delay <= 0:
            return True
        budget = MAX_WAIT_S if timeout_s is None else min(timeout_s, MAX_WAIT_S)
        time.sleep(min(delay, budget))
        return delay <= budget


class RecordedNotifications(NotificationSource):
    """Notifications of a recording, paced by a Pacer; times stay on the recording's clock."""

    def __init__(self, path: str | Path, speed: float | None = None, strict: bool = False) -> None:
        self.reader = RecordingReader(Path(path), strict=strict)
        self._iter = iter(self.reader)
        self._pacer = Pacer(speed)
        self._pending: Notification | None = None

    def recv(self, timeout_s: float | None) -> Notification | None | bool:
        note = self._pending or next(self._iter, None)
        self._pending = None
        if note is not None and not self._pacer.wait_until(note.t_mono, timeout_s):
            self._pending = note
            return False
        return note


MAX_DISTANCE_M = 300.0
"""A range log's distances must lie in (0, MAX_DISTANCE_M]: the DWM1001 is specified for about 60 m
line of sight, so anything beyond a few hundred metres is a corrupt value, not a range."""


def parse_address(text: str, where: str) -> int:
    try:
        value = int(text, 16) if text.lower().startswith("0x") else int(text)
    except ValueError:
        raise RecordingError(f"{where}: expected a UWB address like 0x1a2b, got {text!r}") from None
    if not 0 <= value <= 0xFFFF:
        raise RecordingError(f"{where}: UWB address {text!r} outside 0x0000..0xffff")
    return value


def _address(text: str) -> int | None:
    try:
        value = int(text, 16) if text.strip().lower().startswith("0x") else int(text)
    except ValueError:
        return None
    return value if 0 <= value <= 0xFFFF else None


class CsvRangeSource(RangeSource):
    """A range log (optionally gzip-compressed): ``t,tag,anchor,distance_m,quality``, one range per line.

    A bad row follows the bad-data policy of ``uwb2mav.io.baddata`` (counted per reason in ``bad``,
    reported once, skipped; fatal with ``strict``): wrong field count, a value that is not a number,
    a time that is not finite or runs backwards, a distance outside (0, MAX_DISTANCE_M] (0, negative,
    NaN, inf, 1e6), an unknown address, or a pair that is no tag-anchor pair of two nodes.
    """

    def __init__(self, path: str | Path, network: Network, speed: float | None = None, strict: bool = False,
                 max_line_bytes: int | None = None) -> None:
        self.path = Path(path)
        self.network = network
        self.bad = BadData(str(self.path), strict)
        self.max_line_bytes = max_line_bytes
        self._pacer = Pacer(speed)
        self._fh = open_binary(self.path, "range log")
        self._lines = read_lines(self._fh, self.path, max_line_bytes)
        self._check_header()
        self._rows = self._read()
        self._pending: Range | None = None

    def _check_header(self) -> None:
        first = next(self._lines, None)
        expected = ",".join(RANGE_LOG_HEADER)
        if first is None:
            self._fh.close()
            raise RecordingError(f"{self.path}:1: expected the header {expected}, got an empty file")
        text = first.data.decode("utf-8", errors="replace").lstrip("\ufeff")
        if first.too_long or tuple(h.strip() for h in text.strip().split(",")) != RANGE_LOG_HEADER:
            self._fh.close()
            raise RecordingError(f"{self.path}:1: expected the header {expected}, got {excerpt(text)}")

    def _read(self) -> Iterator[Range]:
        order = TimeOrder()
        bad = self.bad.bad
        with self._fh:
            for line in self._lines:
                n = line.number
                if line.too_long:
                    bad("line too long", n, line.data[:400],
                        f"a line of at most {self.max_line_bytes or DEFAULTS.max_line_bytes} bytes "
                        f"(this one has {line.length})")
                    continue
                try:
                    text = line.data.decode("utf-8")
                except UnicodeDecodeError:
                    bad("invalid UTF-8", n, line.data, "UTF-8 text")
                    continue
                if not text.strip():
                    continue
                row = next(csv.reader([text]), [])
                if len(row) != 5:
                    bad("wrong field count", n, text, f"5 fields {','.join(RANGE_LOG_HEADER)}, got {len(row)}")
                    continue
                try:
                    t, dist, quality = float(row[0]), float(row[3]), int(row[4])
                except ValueError:
                    bad("not a number", n, text, "numbers in t, distance_m and an integer quality")
                    continue
                if not math.isfinite(t):
                    bad("time not finite", n, text, "a finite time t (seconds)")
                    continue
                if not (0.0 < dist <= MAX_DISTANCE_M):  # also NaN
                    bad("bad distance", n, text, f"distance_m in (0, {MAX_DISTANCE_M:g}] metres")
                    continue
                if not 0 <= quality <= 255:
                    bad("bad quality", n, text, "quality 0..255")
                    continue
                tag, anchor = _address(row[1]), _address(row[2])
                if tag is None or anchor is None:
                    bad("bad address", n, text, "UWB addresses like 0x1a2b in tag and anchor")
                    continue
                reason = self._pair_problem(tag, anchor)
                if reason is not None:
                    bad(reason[0], n, text, reason[1])
                    continue
                problem = order.problem(tag, t)
                if problem is not None:
                    bad("time went backwards", n, text, f"t: {problem}")
                    continue
                order.accept(tag, t)
                yield Range(t, tag, anchor, dist, quality)

    def _pair_problem(self, tag: int, anchor: int) -> tuple[str, str] | None:
        net = self.network
        if net.edge(tag, anchor) is not None:
            return None
        t_dev, a_dev = net.device_by_uwb(tag), net.device_by_uwb(anchor)
        if t_dev is None or a_dev is None:
            return "unknown address", f"addresses of the network {net.source}"
        if t_dev.role != "tag" or a_dev.role != "anchor":
            return "not a tag-anchor pair", "a tag address in tag and an anchor address in anchor"
        return "tag and anchor on one node", f"a tag and an anchor of two nodes (both are node {t_dev.node})"

    def _recv_internal(self, timeout_s: float | None) -> list[Range] | None:
        rng = self._pending or next(self._rows, None)
        self._pending = None
        if rng is None:
            return None
        if not self._pacer.wait_until(rng.t, timeout_s):
            self._pending = rng
            return []
        return [rng]

    def close(self) -> None:
        self._rows.close()
        self._fh.close()


def bad_records(source: RangeSource) -> BadData | None:
    """The bad-record counts of a file-backed source (range log or recording), None for others."""
    if isinstance(source, CsvRangeSource):
        return source.bad
    notes = getattr(source, "notes", None)
    if isinstance(notes, RecordedNotifications):
        return notes.reader.bad
    return None


def bad_records_line(source: RangeSource) -> str | None:
    """``"ranges.csv: 4 bad records skipped: ..."`` when the source skipped any, else None."""
    bad = bad_records(source)
    if bad is None or not bad.total:
        return None
    return f"{bad.source}: {bad.total} bad records skipped: {bad.summary()}"


def unknown_tag_lines(source: RangeSource, network_path: str) -> list[str]:
    """One line per BLE address that sent notifications the network file does not know (a
    decoding source's ``unknown_tags``): their ranges were dropped, which usually means a
    recording made with another network file. Empty for sources that decode nothing."""
    decoder = source.decoder if isinstance(source, DecodedSource) else None
    unknown = decoder.unknown_tags if decoder is not None else {}
    lines = [f"  {addr}: {n} notifications from a tag not in {network_path}; their ranges were dropped"
             for addr, n in sorted(unknown.items())]
    if lines:
        lines.append("  (was this recorded with another network file? `uwb2mav inspect` shows the one in its header)")
    return lines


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


def parse_speed(value: str, where: str = "speed") -> float | None:
    """``max`` (None: as fast as possible) or a finite positive factor of real time."""
    if value == "max":
        return None
    try:
        speed = float(value)
    except ValueError:
        speed = math.nan
    if not (math.isfinite(speed) and speed > 0):
        raise ConfigError(where, "speed", f"a finite positive number or 'max', got {value!r}")
    return speed


def _flag(query: dict[str, str], name: str, spec: str) -> bool:
    value = query.get(name, "0").lower()
    if value not in ("0", "1", "true", "false", "yes", "no"):
        raise ConfigError(f"source {spec!r}", name, f"0 or 1, got {value!r}")
    return value in ("1", "true", "yes")


def _max_line(query: dict[str, str], spec: str) -> int | None:
    if "max_line" not in query:
        return None
    try:
        value = int(query["max_line"])
    except ValueError:
        value = 0
    if value < 256:
        raise ConfigError(f"source {spec!r}", "max_line", f"a line length in bytes >= 256, got {query['max_line']!r}")
    return value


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
    where = f"source {spec!r}"
    if scheme in ("replay", "csv"):
        path = parts.netloc + parts.path
        if not path:
            raise ConfigError(where, "path", f"a file name after {scheme}://, as in {scheme}://session.jsonl")
        speed = parse_speed(query.get("speed", "max"), where)
        strict = _flag(query, "strict", spec)
        max_line = _max_line(query, spec)
        if scheme == "csv":
            return CsvRangeSource(path, network, speed, strict, max_line)
        notes = RecordedNotifications(path, speed, strict)
        notes.reader.max_line_bytes = max_line
        return DecodedSource(notes, network, tap)
    plugins = {ep.name: ep for ep in entry_points(group="uwb2mav.sources")}
    if scheme in plugins:
        return plugins[scheme].load()(spec, network, tap, policy)  # type: ignore[no-any-return]
    schemes = ", ".join(f"{s}://" for s in ("ble", "replay", "csv", *sorted(plugins)))
    raise ConfigError(where, "scheme", f"a spec starting {schemes}, got {scheme + '://' if scheme else 'none'}")
