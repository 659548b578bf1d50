"""DWM1001 (PANS firmware) BLE network-node protocol: UUIDs and value codecs.

Every multi-byte field is little-endian. Inside this module lengths are millimetres, as on
the wire; every value that leaves it is in metres.

Location Data value layout::

    type:uint8                        0 position, 1 distances, 2 position and distances
    position   <iiiB                  x, y, z in mm, quality 0..100       (types 0 and 2)
    distances  count:uint8, then count * <HiB: UWB address, mm, quality (types 1 and 2)

An empty value means the device has no data yet.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple

from uwb2mav.errors import CodecError, TruncatedNotification
from uwb2mav.ranges import Range

NETWORK_NODE_SERVICE_UUID = "680c21d9-c946-4c1f-9c11-baa1c21329e7"
OPERATION_MODE_UUID = "3f0afd88-7770-46b0-b5e7-9fc099598964"
NETWORK_ID_UUID = "80f9d8bc-3bff-45bb-a181-2d6a37991208"
LOCATION_DATA_MODE_UUID = "a02b947e-df97-4516-996a-1882521e0ead"
LOCATION_DATA_UUID = "003bbdf2-c634-4b3d-ab56-7ec889b89a37"
PROXY_POSITIONS_UUID = "f4a67d7d-379d-4183-9c03-4b6ea5103291"
DEVICE_INFO_UUID = "1e63b1eb-d4ed-444e-af54-c1e965192501"
STATISTICS_UUID = "0eb2bc59-baf1-4c1c-8535-8a0204c69de5"
UPDATE_RATE_UUID = "7bd47f30-5602-4389-b069-8305731308b6"
PERSISTED_POSITION_UUID = "f0f26c9b-2c8c-49ac-ab60-fe03def1b40c"
ANCHOR_LIST_UUID = "5b10c428-af2f-486f-aee1-9dbd79b6bccb"
MAC_STATS_UUID = "28d01d60-89de-4bfa-b6e9-651ba596232c"
CLUSTER_INFO_UUID = "17b1613e-98f2-4436-bcde-23af17a10c72"
CCCD_UUID = "00002902-0000-1000-8000-00805f9b34fb"

DEFAULT_ATT_MTU = 23
"""ATT MTU before any exchange; a notification then carries at most MTU - 3 = 20 bytes."""
MAX_DISTANCES = 15
"""PANS reports at most 15 distance entries in one value."""
RANGE_STEP_M = 0.00469
"""Resolution of DW1000 two-way ranging (about 4.69 mm)."""

_POSITION = struct.Struct("<iiiB")
_DISTANCE = struct.Struct("<HiB")
_POSITION_SIZE = _POSITION.size
_DISTANCE_SIZE = _DISTANCE.size
_DISTANCE_BLOCKS = [struct.Struct("<" + "HiB" * n) for n in range(256)]
"""One struct per entry count, so a whole distance block unpacks in a single call."""


class LocationDataMode(IntEnum):
    """Content of Location Data, as selected by the Location Data Mode characteristic."""

    POSITION = 0
    DISTANCES = 1
    POSITION_AND_DISTANCES = 2


class Position(NamedTuple):
    """Position computed by the tag's own location engine, metres in the anchors' frame."""

    x_m: float
    y_m: float
    z_m: float
    quality: int


class Distance(NamedTuple):
    """One tag-anchor two-way range."""

    address: int
    """16-bit UWB address of the anchor."""
    distance_m: float
    quality: int


class LocationData(NamedTuple):
    """A decoded Location Data value.

    ``position`` is None unless the type carries one. The distance block is held column-wise
    (one element per anchor): ``addresses``, ``distances_m``, ``qualities`` are None for
    type 0 (position only) and tuples, possibly empty, for types 1 and 2. Columns keep
    decoding to a handful of C-level operations; ``distances`` gives rows. Everything None:
    the empty value (no data yet). Build values with ``LocationData.of``.
    """

    position: Position | None
    addresses: tuple[int, ...] | None
    distances_m: tuple[float, ...] | None
    qualities: tuple[int, ...] | None

    @staticmethod
    def of(position: Position | None = None, distances: Iterable[Distance] | None = None) -> LocationData:
        if distances is None:
            return LocationData(position, None, None, None)
        rows = list(distances)
        return LocationData(position, tuple(r[0] for r in rows), tuple(r[1] for r in rows),
                            tuple(r[2] for r in rows))

    @property
    def distances(self) -> tuple[Distance, ...] | None:
        if self.addresses is None:
            return None
        return tuple(map(Distance, self.addresses, self.distances_m, self.qualities))  # type: ignore[arg-type]

    @property
    def mode(self) -> LocationDataMode | None:
        if self.position is None:
            return None if self.addresses is None else LocationDataMode.DISTANCES
        if self.addresses is None:
            return LocationDataMode.POSITION
        return LocationDataMode.POSITION_AND_DISTANCES


NO_DATA = LocationData(None, None, None, None)


def location_data_size(mode: LocationDataMode, n_distances: int) -> int:
    """Bytes of a Location Data value of ``mode`` with ``n_distances`` entries."""
    size = 1
    if mode != LocationDataMode.DISTANCES:
        size += _POSITION_SIZE
    if mode != LocationDataMode.POSITION:
        size += 1 + n_distances * _DISTANCE_SIZE
    return size


def _truncated(kind: str, have: int, need: int) -> TruncatedNotification:
    return TruncatedNotification(
        f"Location Data truncated: {kind} needs {need} bytes, got {have}. "
        f"A notification carries at most ATT MTU - 3 bytes, 20 at the default MTU of "
        f"{DEFAULT_ATT_MTU} (a 4-anchor 'position and distances' value is "
        f"{location_data_size(LocationDataMode.POSITION_AND_DISTANCES, 4)} bytes). "
        f"Exchange a larger MTU (e.g. 247) or set the tag to 'distances' mode "
        f"(4 anchors = {location_data_size(LocationDataMode.DISTANCES, 4)} bytes)."
    )


_MM_TO_M = (1000.0).__rtruediv__
_new = tuple.__new__


def _negative(values: tuple[int, ...]) -> CodecError:
    mm = values[1::3]
    k = mm.index(min(mm))
    return CodecError(f"Location Data: negative distance {mm[k] / 1000:.3f} m to anchor 0x{values[3 * k]:04x}")


def _block_decoder(count: int) -> Callable[[bytes | bytearray | memoryview, int, Position | None], LocationData]:
    """A decoder of a ``count``-entry distance block with the entries unrolled.

    Unrolled code builds the three columns from local names in single tuple displays, which
    keeps decoding within a small factor of a bare struct loop.
    """
    names = [(f"a{k}", f"d{k}", f"q{k}") for k in range(count)]
    unpacked = ", ".join(n for row in names for n in row)
    tup = lambda items: "(" + "".join(f"{i}, " for i in items) + ")"  # noqa: E731
    src = (
        f"def decode(payload, offset, position):\n"
        f"    {unpacked}, = unpack(payload, offset)\n"
        f"    if {' or '.join(f'{d} < 0' for _, d, _ in names)}:\n"
        f"        raise negative(unpack(payload, offset))\n"
        f"    return new(LocationData, (position, "
        f"{tup(a for a, _, _ in names)}, {tup(f'{d} / 1000.0' for _, d, _ in names)}, "
        f"{tup(q for _, _, q in names)}))\n"
    )
    scope = {"unpack": _DISTANCE_BLOCKS[count].unpack_from, "negative": _negative, "new": _new,
             "LocationData": LocationData}
    exec(src, scope)  # noqa: S102 - generated from the fixed template above
    return scope["decode"]  # type: ignore[no-any-return]


_BLOCK_DECODERS = [_block_decoder(n) for n in range(1, MAX_DISTANCES + 1)]


def _ranges_decoder(count: int) -> Callable[[bytes | bytearray | memoryview, float, int], list[Range] | None]:
    """A decoder of a whole distances-mode value (type 1) of ``count`` entries straight into
    ``Range`` rows, unrolled as ``_block_decoder``'s; None for any other value."""
    names = [(f"a{k}", f"d{k}", f"q{k}") for k in range(count)]
    unpacked = ", ".join(n for row in names for n in row)
    rows = ", ".join(f"new(Range, (t, tag, {a}, {d} / 1000.0, {q}))" for a, d, q in names)
    src = (
        f"def decode(payload, t, tag):\n"
        f"    if payload[0] != 1 or payload[1] != {count}:\n"
        f"        return None\n"
        f"    {unpacked}, = unpack(payload, 2)\n"
        f"    if {' or '.join(f'{d} < 0' for _, d, _ in names)}:\n"
        f"        return None\n"
        f"    return [{rows}]\n"
    )
    scope = {"unpack": _DISTANCE_BLOCKS[count].unpack_from, "new": _new, "Range": Range}
    exec(src, scope)  # noqa: S102 - generated from the fixed template above
    return scope["decode"]  # type: ignore[no-any-return]


RANGES_BY_SIZE: dict[int, Callable[[bytes | bytearray | memoryview, float, int], list[Range] | None]] = {
    2 + _DISTANCE_SIZE * n: _ranges_decoder(n) for n in range(1, MAX_DISTANCES + 1)}
"""``decode_ranges`` by value size: the decoder of the distances-mode value of that size (each
returns None for any other value of the size)."""


def decode_ranges(payload: bytes | bytearray | memoryview, t: float, tag: int) -> list[Range] | None:
    """The ranges of a well-formed distances-mode value (type 1, 1 to ``MAX_DISTANCES`` entries,
    no negative distance) as ``Range(t, tag, anchor, metres, quality)`` rows, in the value's
    order: the rows ``decode_location_data``'s columns give, in one step. None for every other
    value (empty, with a position, truncated, trailing bytes, a negative distance): those go
    through ``decode_location_data``, which says what is wrong."""
    decode = RANGES_BY_SIZE.get(len(payload))
    return None if decode is None else decode(payload, t, tag)


def _generic_block(payload: bytes | bytearray | memoryview, offset: int, count: int,
                   position: Position | None) -> LocationData:
    values = _DISTANCE_BLOCKS[count].unpack_from(payload, offset)
    if min(values[1::3]) < 0:
        raise _negative(values)
    return _new(LocationData, (position, values[0::3], tuple(map(_MM_TO_M, values[1::3])), values[2::3]))


def decode_location_data(payload: bytes | bytearray | memoryview) -> LocationData:
    """Decode a Location Data value by its own type byte.

    Raises TruncatedNotification when the value is shorter than its type and count
    promise, and CodecError for an unknown type, trailing bytes or a negative distance.
    """
    size = len(payload)
    if size == 0:
        return NO_DATA
    kind = payload[0]
    if kind == 1 and size > 1:
        count = payload[1]
        if size == 2 + 7 * count and 0 < count <= MAX_DISTANCES:
            return _BLOCK_DECODERS[count - 1](payload, 2, None)
        position = None
        offset = 1
    elif kind == 1:
        position = None
        offset = 1
    elif kind == 0 or kind == 2:
        if size < 1 + _POSITION_SIZE:
            raise _truncated("the position", size, 1 + _POSITION_SIZE)
        x, y, z, q = _POSITION.unpack_from(payload, 1)
        position = _new(Position, (x / 1000.0, y / 1000.0, z / 1000.0, q))
        offset = 1 + _POSITION_SIZE
        if kind == 0:
            if size != offset:
                raise CodecError(
                    f"Location Data: {size - offset} trailing bytes after a type-0 value "
                    f"(expected {offset} bytes)"
                )
            return _new(LocationData, (position, None, None, None))
    else:
        raise CodecError(f"Location Data: unknown type byte {kind} (expected 0, 1 or 2)")
    if size <= offset:
        raise _truncated("the distance count", size, offset + 1)
    count = payload[offset]
    end = offset + 1 + count * _DISTANCE_SIZE
    if size != end:
        if size < end:
            raise _truncated(f"{count} distance entries", size, end)
        raise CodecError(
            f"Location Data: {size - end} trailing bytes after {count} distance entries "
            f"(expected {end} bytes)"
        )
    if count == 0:
        return _new(LocationData, (position, (), (), ()))
    if count <= MAX_DISTANCES:
        return _BLOCK_DECODERS[count - 1](payload, offset + 1, position)
    return _generic_block(payload, offset + 1, count, position)


def _mm(value_m: float, field: str) -> int:
    mm = round(value_m * 1000.0)
    if not -(2**31) <= mm < 2**31:
        raise CodecError(f"Location Data: {field} {value_m} m does not fit an int32 of mm")
    return mm


def encode_location_data(data: LocationData) -> bytes:
    """Encode ``data`` exactly as the firmware would; the inverse of decode_location_data.

    Metres are rounded to whole millimetres.
    """
    mode = data.mode
    if mode is None:
        return b""
    parts = [bytes([mode])]
    if data.position is not None:
        p = data.position
        if not 0 <= p.quality <= 255:
            raise CodecError(f"Location Data: position quality {p.quality} outside 0..255")
        parts.append(
            _POSITION.pack(_mm(p.x_m, "x"), _mm(p.y_m, "y"), _mm(p.z_m, "z"), p.quality)
        )
    rows = data.distances
    if rows is not None:
        if len(rows) > 255:
            raise CodecError("Location Data: more than 255 distance entries")
        parts.append(bytes([len(rows)]))
        for d in rows:
            if d.distance_m < 0:
                raise CodecError(f"Location Data: negative distance {d.distance_m} m")
            if not 0 <= d.address <= 0xFFFF or not 0 <= d.quality <= 255:
                raise CodecError(
                    f"Location Data: address 0x{d.address:x} or quality {d.quality} out of range"
                )
            parts.append(_DISTANCE.pack(d.address, _mm(d.distance_m, "distance"), d.quality))
    return b"".join(parts)


def decode_location_data_mode(value: bytes | bytearray) -> LocationDataMode:
    """Decode the one-byte Location Data Mode characteristic."""
    if len(value) != 1:
        raise CodecError(f"Location Data Mode: expected 1 byte, got {len(value)}")
    try:
        return LocationDataMode(value[0])
    except ValueError:
        raise CodecError(
            f"Location Data Mode: unknown value {value[0]} (expected 0, 1 or 2)"
        ) from None


def encode_location_data_mode(mode: LocationDataMode) -> bytes:
    return bytes([LocationDataMode(mode)])


_UWB_MODES = ("off", "passive", "active")


@dataclass(frozen=True)
class OperationMode:
    """The two-byte Operation Mode characteristic (PANS BLE API, section 7.1.2)."""

    role: str = "tag"
    """'tag' or 'anchor' (byte 0 bit 7)."""
    uwb_mode: str = "active"
    """'off', 'passive' or 'active' (byte 0 bits 6-5)."""
    firmware: int = 1
    """Running firmware image, 1 or 2 (byte 0 bit 4)."""
    accelerometer: bool = True
    led: bool = True
    firmware_update: bool = False
    initiator: bool = False
    """Anchor acts as initiator (byte 1 bit 7)."""
    low_power: bool = False
    """Tag low-power mode (byte 1 bit 6)."""
    location_engine: bool = True
    """Tag computes its own position (byte 1 bit 5)."""

    def __post_init__(self) -> None:
        if self.role not in ("tag", "anchor"):
            raise CodecError(f"Operation Mode: role {self.role!r} (expected 'tag' or 'anchor')")
        if self.uwb_mode not in _UWB_MODES:
            raise CodecError(f"Operation Mode: uwb_mode {self.uwb_mode!r} (expected {_UWB_MODES})")
        if self.firmware not in (1, 2):
            raise CodecError(f"Operation Mode: firmware {self.firmware} (expected 1 or 2)")


def decode_operation_mode(value: bytes | bytearray) -> OperationMode:
    if len(value) != 2:
        raise CodecError(f"Operation Mode: expected 2 bytes, got {len(value)}")
    b0, b1 = value[0], value[1]
    uwb = (b0 >> 5) & 0x3
    if uwb == 3:
        raise CodecError("Operation Mode: UWB mode bits 0b11 are reserved")
    return OperationMode(
        role="anchor" if b0 & 0x80 else "tag",
        uwb_mode=_UWB_MODES[uwb],
        firmware=2 if b0 & 0x10 else 1,
        accelerometer=bool(b0 & 0x08),
        led=bool(b0 & 0x04),
        firmware_update=bool(b0 & 0x02),
        initiator=bool(b1 & 0x80),
        low_power=bool(b1 & 0x40),
        location_engine=bool(b1 & 0x20),
    )


def encode_operation_mode(mode: OperationMode) -> bytes:
    b0 = (
        (0x80 if mode.role == "anchor" else 0)
        | (_UWB_MODES.index(mode.uwb_mode) << 5)
        | (0x10 if mode.firmware == 2 else 0)
        | (0x08 if mode.accelerometer else 0)
        | (0x04 if mode.led else 0)
        | (0x02 if mode.firmware_update else 0)
    )
    b1 = (
        (0x80 if mode.initiator else 0)
        | (0x40 if mode.low_power else 0)
        | (0x20 if mode.location_engine else 0)
    )
    return bytes([b0, b1])


_UPDATE_RATE = struct.Struct("<II")


@dataclass(frozen=True)
class UpdateRate:
    """Update Rate characteristic: intervals in milliseconds (100 ms = 10 Hz)."""

    normal_ms: int = 100
    stationary_ms: int = 100


def decode_update_rate(value: bytes | bytearray) -> UpdateRate:
    if len(value) != _UPDATE_RATE.size:
        raise CodecError(f"Update Rate: expected {_UPDATE_RATE.size} bytes, got {len(value)}")
    return UpdateRate(*_UPDATE_RATE.unpack(value))


def encode_update_rate(rate: UpdateRate) -> bytes:
    return _UPDATE_RATE.pack(rate.normal_ms, rate.stationary_ms)


_DEVICE_INFO = struct.Struct("<QIIIIIB")


@dataclass(frozen=True)
class DeviceInfo:
    """Device Info characteristic (29 bytes)."""

    node_id: int
    """64-bit node id; its low 16 bits are the UWB address."""
    hw_version: int
    fw1_version: int
    fw2_version: int
    fw1_checksum: int
    fw2_checksum: int
    flags: int

    @property
    def uwb_address(self) -> int:
        return self.node_id & 0xFFFF


def decode_device_info(value: bytes | bytearray) -> DeviceInfo:
    if len(value) != _DEVICE_INFO.size:
        raise CodecError(f"Device Info: expected {_DEVICE_INFO.size} bytes, got {len(value)}")
    return DeviceInfo(*_DEVICE_INFO.unpack(value))


def encode_device_info(info: DeviceInfo) -> bytes:
    return _DEVICE_INFO.pack(
        info.node_id,
        info.hw_version,
        info.fw1_version,
        info.fw2_version,
        info.fw1_checksum,
        info.fw2_checksum,
        info.flags,
    )
