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
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from uwb2mav import __version__
from uwb2mav.errors import RecordingError
from uwb2mav.network import Network
from uwb2mav.ranges import Notification

RECORDING_FORMAT = "uwb2mav-recording"
RECORDING_VERSIONS = (1,)

log = logging.getLogger(__name__)


class RecordingWriter:
    """Appends notifications to a recording, one flushed line each."""

    def __init__(self, path: str | Path, network: Network | None, *, fsync: bool = False) -> None:
        self.path = Path(path)
        self._fsync = fsync
        self._fh: IO[str] = self.path.open("w", encoding="utf-8", buffering=1)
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
    """Reads a recording: ``header`` at once, notifications by iteration.

    A torn last line (a crash while writing) is reported and skipped. A malformed line
    elsewhere raises RecordingError naming the file and line when ``strict``; otherwise it
    is logged, counted in ``bad_lines`` and skipped.
    """

    path: Path
    strict: bool = True
    header: dict[str, Any] = field(init=False)
    bad_lines: int = field(init=False, default=0)
    torn_tail: bool = field(init=False, default=False)

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        try:
            with self.path.open("r", encoding="utf-8") as fh:
                first = fh.readline()
        except FileNotFoundError:
            raise RecordingError(f"{self.path}: no such recording") from None
        except UnicodeDecodeError:
            raise RecordingError(f"{self.path}:1: not a text file") from None
        try:
            header = json.loads(first)
        except json.JSONDecodeError:
            raise RecordingError(
                f"{self.path}:1: expected a JSON header line with format {RECORDING_FORMAT!r}"
            ) from None
        if not isinstance(header, dict) or header.get("format") != RECORDING_FORMAT:
            raise RecordingError(f"{self.path}:1: not a {RECORDING_FORMAT} file")
        if header.get("version") not in RECORDING_VERSIONS:
            raise RecordingError(
                f"{self.path}:1: recording version {header.get('version')!r} is not one this "
                f"software ({__version__}) reads ({', '.join(map(str, RECORDING_VERSIONS))}); "
                "use a newer uwb2mav"
            )
        self.header = header

    @property
    def network_dict(self) -> dict[str, Any] | None:
        return self.header.get("network")

    def __iter__(self) -> Iterator[Notification]:
        self.bad_lines = 0
        with self.path.open("r", encoding="utf-8", errors="replace") as fh:
            fh.readline()
            lineno = 1
            for line in fh:
                lineno += 1
                try:
                    rec = json.loads(line)
                    note = Notification(
                        float(rec["t_mono"]),
                        float(rec["t_wall"]),
                        str(rec["tag"]).upper(),
                        bytes.fromhex(rec["hex"]),
                    )
                except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
                    if not line.endswith("\n"):
                        self.torn_tail = True
                        log.warning("%s:%d: torn last line skipped (a crash while writing)", self.path, lineno)
                        return
                    msg = (
                        f"{self.path}:{lineno}: expected a notification line with "
                        f"t_wall, t_mono, tag, hex ({exc.__class__.__name__}: {exc})"
                    )
                    if self.strict:
                        raise RecordingError(msg) from None
                    self.bad_lines += 1
                    log.warning("%s; skipped", msg)
                    continue
                yield note
