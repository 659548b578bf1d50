"""One policy for bad records in every data stream (range logs, recordings).

A bad record is skipped and counted per reason; the first of each reason is logged once,
with its file and line number and at most ``EXCERPT_CHARS`` characters of the line. With
``strict`` the first bad record raises ``RecordingError`` instead. Lines are read with a
length bound (``max_line_bytes``, default 64 KiB), so no single line can exhaust memory;
gzip-compressed files (``.gz``, or the gzip magic bytes) are read transparently.

The command line sets the process-wide defaults (``--strict``, ``--max-line-bytes``) with
``configure``; a reader asked for leniency is still strict when the process is.
"""

from __future__ import annotations

import gzip
import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from uwb2mav.errors import RecordingError

log = logging.getLogger(__name__)

EXCERPT_CHARS = 200
"""At most this many characters of a bad line go into a message."""

DEFAULT_MAX_LINE_BYTES = 64 * 1024

GZIP_MAGIC = b"\x1f\x8b"

REORDER_TOLERANCE_S = 0.5
"""Records of different tags may be this far (s) out of time order: live acquisition stamps each
notification in its tag's own thread before the shared queue orders them. A tag's own records
never go backwards."""


class TimeOrder:
    """Accepts a time per stream key when it does not run backwards: not before that key's last,
    nor more than ``REORDER_TOLERANCE_S`` before the latest of all keys."""

    def __init__(self) -> None:
        self.last: dict[object, float] = {}
        self.latest = -math.inf

    def problem(self, key: object, t: float) -> str | None:
        """What the previous times expected instead of ``t``, or None when ``t`` is in order."""
        own = self.last.get(key, -math.inf)
        if t < own:
            return f"a time >= {own!r} (this tag's previous; a tag's records are in time order)"
        if t < self.latest - REORDER_TOLERANCE_S:
            return (f"a time >= {self.latest - REORDER_TOLERANCE_S!r} (at most {REORDER_TOLERANCE_S:g} s before "
                    f"the latest record, {self.latest!r})")
        return None

    def accept(self, key: object, t: float) -> None:
        self.last[key] = t
        self.latest = max(self.latest, t)


@dataclass
class Defaults:
    strict: bool = False
    max_line_bytes: int = DEFAULT_MAX_LINE_BYTES


DEFAULTS = Defaults()


def configure(strict: bool | None = None, max_line_bytes: int | None = None) -> None:
    """Set the process-wide policy (the CLI's ``--strict`` and ``--max-line-bytes``)."""
    if strict is not None:
        DEFAULTS.strict = strict
    if max_line_bytes is not None:
        if max_line_bytes < 256:
            raise ValueError("max_line_bytes must be at least 256")
        DEFAULTS.max_line_bytes = max_line_bytes


def excerpt(text: str | bytes) -> str:
    """The first ``EXCERPT_CHARS`` characters of a line, quoted, with its length when cut."""
    if isinstance(text, bytes):
        text = text.decode("utf-8", errors="replace")
    text = text.rstrip("\r\n")
    if len(text) <= EXCERPT_CHARS:
        return repr(text)
    return f"{text[:EXCERPT_CHARS]!r}... ({len(text)} characters)"


@dataclass
class BadData:
    """Counts bad records of one file per reason; raises on the first when ``strict``."""

    source: str
    strict: bool = False
    counts: dict[str, int] = field(default_factory=dict)
    first_line: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.strict = self.strict or DEFAULTS.strict

    def bad(self, reason: str, lineno: int, line: str | bytes, expected: str) -> None:
        """Record one bad record: ``reason`` is a short key ("bad distance"), ``expected`` says what
        the line should have held."""
        msg = f"{self.source}:{lineno}: {reason}: expected {expected}, got {excerpt(line)}"
        if self.strict:
            raise RecordingError(msg + " (--strict: stopping at the first bad record)")
        if reason not in self.counts:
            self.first_line[reason] = lineno
            log.warning("%s; skipped (further %r lines are counted, not shown)", msg, reason)
        self.counts[reason] = self.counts.get(reason, 0) + 1

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def summary(self) -> str:
        """``"3 bad distance (first at line 4), 1 unknown address (first at line 9)"``; empty when clean."""
        return ", ".join(f"{n} {reason} (first at line {self.first_line[reason]})"
                         for reason, n in sorted(self.counts.items()))


def open_binary(path: Path, what: str) -> IO[bytes]:
    """Open a data file for reading bytes, decompressing gzip; OS errors become RecordingError."""
    try:
        fh: IO[bytes] = path.open("rb")
    except FileNotFoundError:
        raise RecordingError(f"{path}: no such {what}") from None
    except IsADirectoryError:
        raise RecordingError(f"{path}: expected a {what} file, got a directory") from None
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read the {what} ({exc.strerror or exc})") from None
    try:
        magic = fh.peek(2)[:2] if hasattr(fh, "peek") else b""
    except OSError as exc:
        fh.close()
        raise RecordingError(f"{path}: cannot read the {what} ({exc.strerror or exc})") from None
    if magic == GZIP_MAGIC:
        return gzip.GzipFile(fileobj=fh, mode="rb")  # type: ignore[return-value]
    return fh


@dataclass
class Line:
    number: int
    data: bytes
    """The line's bytes, newline included when present; cut at the bound when ``too_long``."""
    too_long: bool = False
    length: int = 0
    """The full length in bytes (also when cut)."""


def read_lines(fh: IO[bytes], path: Path, max_line_bytes: int | None = None) -> Iterator[Line]:
    """Lines of a binary stream, each at most ``max_line_bytes``; a longer line is yielded cut,
    with ``too_long`` set, and the rest of it is read past in bounded chunks."""
    limit = max_line_bytes or DEFAULTS.max_line_bytes
    number = 0
    while True:
        try:
            data = fh.readline(limit + 1)
        except (OSError, EOFError, gzip.BadGzipFile) as exc:
            raise RecordingError(f"{path}:{number + 1}: cannot read ({exc}); a damaged or truncated file") from None
        if not data:
            return
        number += 1
        if len(data) <= limit:
            yield Line(number, data, False, len(data))
            continue
        length = len(data)
        tail = data
        while not tail.endswith(b"\n"):
            try:
                tail = fh.readline(limit)
            except (OSError, EOFError, gzip.BadGzipFile) as exc:
                raise RecordingError(f"{path}:{number}: cannot read ({exc}); a damaged or truncated file") from None
            if not tail:
                break
            length += len(tail)
        yield Line(number, data[:limit], True, length)
