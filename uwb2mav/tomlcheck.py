"""Small helpers to read validated values out of parsed TOML tables.

Every failure raises ConfigError naming the file, the dotted key and what was expected.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

from uwb2mav.errors import ConfigError

MAX_TOML_BYTES = 16 * 1024 * 1024
"""Larger files are refused before parsing: no configuration file of the project comes near."""


def load_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; every OS, decode or syntax error becomes a one-line ConfigError."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            raw = fh.read(MAX_TOML_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(str(path), "file", "an existing TOML file (no such file)") from None
    except IsADirectoryError:
        raise ConfigError(str(path), "file", "a TOML file, not a directory") from None
    except OSError as exc:
        raise ConfigError(str(path), "file", f"a readable TOML file ({exc.strerror or exc})") from None
    if len(raw) > MAX_TOML_BYTES:
        raise ConfigError(str(path), "file", f"a TOML file of at most {MAX_TOML_BYTES // 2**20} MiB")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise ConfigError(str(path), f"line {line}", "UTF-8 text (a TOML file); this looks binary") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), "syntax", f"valid TOML ({exc})") from None


def _bounds(lo: float | None, hi: float | None, sep: str) -> str:
    """``in 1..5`` / ``in [0.1, 2]``, or ``>= lo`` / ``<= hi`` when one side is open."""
    if lo is not None and hi is not None:
        return f"in {lo}..{hi}" if sep == ".." else f"in [{lo}, {hi}]"
    return f">= {lo}" if lo is not None else f"<= {hi}"


class Table:
    """A TOML table with its file and dotted path, handing out checked values."""

    def __init__(self, data: dict[str, Any], source: str, path: str = "") -> None:
        if not isinstance(data, dict):
            raise ConfigError(source, path or "<root>", "a table")
        self.data = data
        self.source = source
        self.path = path
        self._seen: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def error(self, name: str, expected: str) -> ConfigError:
        return ConfigError(self.source, self.key(name), expected)

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str, default: Any = ...) -> Any:
        self._seen.add(name)
        if name not in self.data:
            if default is ...:
                raise self.error(name, "a value (missing)")
            return default
        return self.data[name]

    def int(self, name: str, default: Any = ..., lo: int | None = None, hi: int | None = None) -> Any:
        value = self.raw(name, default)
        if value is default and default is not ...:
            return value
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(name, f"an integer, got {value!r}")
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise self.error(name, f"an integer {_bounds(lo, hi, '..')}, got {value}")
        return value

    def float(self, name: str, default: Any = ..., lo: float | None = None, hi: float | None = None) -> Any:
        value = self.raw(name, default)
        if value is default and default is not ...:
            return value
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.error(name, f"a finite number, got {value!r}")
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise self.error(name, f"a number {_bounds(lo, hi, ', ')}, got {value}")
        return float(value)

    def str(self, name: str, default: Any = ..., choices: tuple[str, ...] | None = None) -> Any:
        value = self.raw(name, default)
        if value is default and default is not ...:
            return value
        if not isinstance(value, str):
            raise self.error(name, f"a string, got {value!r}")
        if choices is not None and value not in choices:
            raise self.error(name, f"one of {', '.join(choices)}, got {value!r}")
        return value

    def bool(self, name: str, default: Any = ...) -> Any:
        value = self.raw(name, default)
        if not isinstance(value, bool):
            raise self.error(name, f"true or false, got {value!r}")
        return value

    def table(self, name: str, optional: bool = False) -> Table:
        """The sub-table ``name``; an empty table when missing and ``optional``."""
        if optional and name not in self.data:
            self._seen.add(name)
            return Table({}, self.source, self.key(name))
        value = self.raw(name)
        if not isinstance(value, dict):
            raise self.error(name, "a table")
        return Table(value, self.source, self.key(name))

    def tables(self, name: str, optional: bool = False) -> list[Table]:
        """The array of tables ``name``; empty when missing and ``optional``."""
        if optional and name not in self.data:
            self._seen.add(name)
            return []
        value = self.raw(name)
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            raise self.error(name, "an array of tables ([[...]])")
        return [Table(v, self.source, f"{self.key(name)}[{i}]") for i, v in enumerate(value)]

    def reject_unknown(self) -> None:
        unknown = sorted(set(self.data) - self._seen)
        if unknown:
            raise self.error(unknown[0], "no such key (unknown key; check spelling)")


def check_format(table: Table, fmt: str, versions: tuple[int, ...]) -> int:
    """Check the required ``format`` and ``version`` keys of a versioned file; return the version.

    A missing key's message gives the line to add.
    """
    if not table.has("format"):
        raise table.error("format", f'a value (missing); add the line  format = "{fmt}"  at the top of the file')
    found = table.str("format")
    if found != fmt:
        raise table.error("format", f"{fmt!r}, got {found!r}")
    if not table.has("version"):
        raise table.error("version", f"a value (missing); add the line  version = {versions[-1]}  after format")
    version = table.int("version")
    if version not in versions:
        raise table.error(
            "version", f"a version this software reads ({', '.join(map(str, versions))}), got {version}"
        )
    return version


LINK_SCHEMES = ("udpout", "udpin", "udp", "udpbcast", "tcp", "tcpin")
"""Network link schemes of pymavlink connection strings; serial links are device paths."""

SERIAL_PREFIXES = ("/dev/", "COM")


def link_problem(spec: str) -> str | None:
    """What is wrong with a MAVLink link spec, or None when it is usable.

    Accepted: ``udpout:HOST:PORT``, ``udpin:HOST:PORT``, ``udp:``/``udpbcast:``/``tcp:``/``tcpin:HOST:PORT``,
    and serial devices ``/dev/ttyUSB0`` or ``/dev/ttyAMA0,921600`` (``COM3`` on Windows). A bare
    ``HOST:PORT`` is refused: pymavlink would silently listen on it.
    """
    expected = ("an explicit link such as udpout:127.0.0.1:14551, udpin:0.0.0.0:14550, tcp:HOST:PORT "
                "or /dev/ttyAMA0,921600")
    if spec.startswith(SERIAL_PREFIXES):
        _, _, baud = spec.partition(",")
        if baud and not (baud.isdigit() and int(baud) > 0):
            return f"a serial device with a positive baud rate (/dev/ttyAMA0,921600), got {spec!r}"
        return None
    scheme, sep, rest = spec.partition(":")
    if not sep or scheme not in LINK_SCHEMES:
        return f"{expected}, got {spec!r}"
    host, sep, port = rest.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        return f"{scheme}:HOST:PORT with a port 1..65535, got {spec!r}"
    return None
