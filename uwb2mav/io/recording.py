"""Recordings: JSON Lines of raw Location Data notifications.

Line 1 is a header::

    {"format": "uwb2mav-recording", "version": 1, "software": "0.1.0",
     "start_wall": 1765700000.0, "start_mono": 1234.5, "network": {...}}

then one line per notification::

    {"t_wall": 1765700000.1, "t_mono": 1234.6, "tag": "C4:0B:3A:1D:00:01", "hex": "0102..."}

Each line is written whole and flushed, so a crash loses at most the line being written.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from uwb2mav import __version__
from uwb2mav.errors import RecordingError
from uwb2mav.io.baddata import DEFAULTS, BadData, Line, TimeOrder, excerpt, open_binary, read_lines
from uwb2mav.network import Network
from uwb2mav.ranges import Notification

RECORDING_FORMAT = "uwb2mav-recording"
RECORDING_VERSIONS = (1,)

log = logging.getLogger(__name__)


class RecordingWriter:
    """Appends notifications to a recording, one flushed line each.

    With ``overwrite`` False an existing file is refused (the CLI's ``--force`` sets it).
    """

    def __init__(self, path: str | Path, network: Network | None, *, fsync: bool = False,
                 overwrite: bool = True) -> None:
        self.path = Path(path)
        self._fsync = fsync
        if not overwrite and self.path.exists():
            raise OutputExists(f"{self.path}: the recording exists; pass --force to overwrite it, or choose "
                               "another --out")
        try:
            self._fh: IO[str] = self.path.open("w", encoding="utf-8", buffering=1)
        except IsADirectoryError:
            raise RecordingError(f"{self.path}: expected a file name for the recording, got a directory") from None
        except FileNotFoundError:
            raise RecordingError(f"{self.path}: cannot create the recording: the directory "
                                 f"{self.path.parent} does not exist") from None
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot create the recording ({exc.strerror or exc})") from None
        self.count = 0
        header = {
            "format": RECORDING_FORMAT,
            "version": RECORDING_VERSIONS[-1],
            "software": __version__,
            "start_wall": time.time(),
            "start_mono": time.monotonic(),
            "network": network.to_dict() if network is not None else None,
        }
        self._write(json.dumps(header, separators=(",", ":")))

    def _write(self, line: str) -> None:
        self._fh.write(line + "\n")
        self._fh.flush()
        if self._fsync:
            os.fsync(self._fh.fileno())

    def write(self, note: Notification) -> None:
        self._write(
            f'{{"t_wall":{note.t_wall!r},"t_mono":{note.t_mono!r},'
            f'"tag":"{note.tag_ble}","hex":"{note.payload.hex()}"}}'
        )
        self.count += 1

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class RecordingReader:
    """Reads a recording (optionally gzip-compressed): ``header`` at once, notifications by iteration.

    A torn last line (a crash while writing) is reported and skipped. Any other bad line
    (not JSON, invalid UTF-8, longer than ``max_line_bytes``, missing fields, a time that is
    not finite or runs backwards) follows the bad-data policy of ``uwb2mav.io.baddata``:
    with ``strict`` it raises RecordingError naming the file and line; otherwise it is
    counted per reason in ``bad`` (``bad_lines`` in all), reported once and skipped.
    """

    path: Path
    strict: bool = True
    max_line_bytes: int | None = None
    header: dict[str, Any] = field(init=False)
    bad_lines: int = field(init=False, default=0)
    torn_tail: bool = field(init=False, default=False)
    bad: BadData = field(init=False)

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        self.bad = BadData(str(self.path), self.strict)
        with open_binary(self.path, "recording") as fh:
            first = next(read_lines(fh, self.path, self.max_line_bytes), None)
        if first is None:
            raise RecordingError(f"{self.path}:1: expected a JSON header line with format {RECORDING_FORMAT!r}, "
                                 "got an empty file")
        if first.too_long:
            raise RecordingError(f"{self.path}:1: expected a JSON header line with format {RECORDING_FORMAT!r}, "
                                 f"got a line of {first.length} bytes (not a recording)")
        try:
            text = first.data.decode("utf-8")
        except UnicodeDecodeError:
            raise RecordingError(f"{self.path}:1: expected a JSON header line with format {RECORDING_FORMAT!r}, "
                                 "got bytes that are not UTF-8 text (not a recording)") from None
        try:
            header = json.loads(text)
        except json.JSONDecodeError:
            raise RecordingError(
                f"{self.path}:1: expected a JSON header line with format {RECORDING_FORMAT!r}, got {excerpt(text)}"
            ) from None
        if not isinstance(header, dict) or header.get("format") != RECORDING_FORMAT:
            found = header.get("format") if isinstance(header, dict) else header
            raise RecordingError(f"{self.path}:1: format: expected {RECORDING_FORMAT!r}, got {found!r} "
                                 "(not a recording)")
        if header.get("version") not in RECORDING_VERSIONS:
            raise RecordingError(
                f"{self.path}:1: version: expected one this software ({__version__}) reads "
                f"({', '.join(map(str, RECORDING_VERSIONS))}), got {header.get('version')!r}; use a newer uwb2mav"
            )
        self.header = header

    @property
    def network_dict(self) -> dict[str, Any] | None:
        return self.header.get("network")

    def __iter__(self) -> Iterator[Notification]:
        self.bad = BadData(str(self.path), self.strict)
        self.bad_lines = 0
        self.torn_tail = False
        order = TimeOrder()
        with open_binary(self.path, "recording") as fh:
            lines = read_lines(fh, self.path, self.max_line_bytes)
            next(lines, None)
            for line in lines:
                note = self._parse(line, order)
                self.bad_lines = self.bad.total
                if note is None:
                    if self.torn_tail:
                        return
                    continue
                order.accept(note.tag_ble, note.t_mono)
                yield note

    def _parse(self, line: Line, order: TimeOrder) -> Notification | None:
        expected = "a notification line {\"t_wall\": s, \"t_mono\": s, \"tag\": \"C4:0B:...\", \"hex\": \"...\"}"
        if line.too_long:
            self.bad.bad("line too long", line.number, line.data[:400],
                         f"a line of at most {self.max_line_bytes or DEFAULTS.max_line_bytes} bytes "
                         f"(this one has {line.length})")
            return None
        try:
            text = line.data.decode("utf-8")
        except UnicodeDecodeError:
            self.bad.bad("invalid UTF-8", line.number, line.data, "UTF-8 text")
            return None
        try:
            rec = json.loads(text)
            note = Notification(float(rec["t_mono"]), float(rec["t_wall"]), str(rec["tag"]).upper(),
                                bytes.fromhex(rec["hex"]))
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
            if not text.endswith("\n"):
                self.torn_tail = True
                log.warning("%s:%d: torn last line skipped (a crash while writing)", self.path, line.number)
                return None
            reason = "not JSON" if isinstance(exc, json.JSONDecodeError) else "bad notification fields"
            self.bad.bad(reason, line.number, text, expected)
            return None
        if not (math.isfinite(note.t_mono) and math.isfinite(note.t_wall)):
            self.bad.bad("time not finite", line.number, text, "finite t_mono and t_wall (seconds)")
            return None
        problem = order.problem(note.tag_ble, note.t_mono)
        if problem is not None:
            self.bad.bad("time went backwards", line.number, text, f"t_mono: {problem}")
            return None
        return note


class OutputExists(RecordingError):
    """An output file exists and overwriting was not asked for."""
