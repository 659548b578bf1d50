from __future__ import annotations

import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uwb2mav.ble import dwm1001 as dwm
from uwb2mav.ble.dwm1001 import Distance, LocationData, LocationDataMode, Position
from uwb2mav.errors import CodecError, TruncatedNotification
from uwb2mav.ranges import Range


def test_distances_mode_by_hand() -> None:
    # type 1, count 2, anchor 0x1a00 at 3000 mm q100, anchor 0x1b00 at 4243 mm q 95
    payload = bytes.fromhex("01" "02" "001a" "b80b0000" "64" "001b" "93100000" "5f")
    data = dwm.decode_location_data(payload)
    assert data.position is None
    assert data.distances == (Distance(0x1A00, 3.0, 100), Distance(0x1B00, 4.243, 95))
    assert data.mode == LocationDataMode.DISTANCES
    assert dwm.encode_location_data(data) == payload


def test_position_mode_by_hand() -> None:
    payload = bytes.fromhex("00" "e8030000" "30f8ffff" "00000000" "32")
    data = dwm.decode_location_data(payload)
    assert data.position == Position(1.0, -2.0, 0.0, 50)
    assert data.distances is None


def test_position_and_distances_by_hand() -> None:
    payload = bytes.fromhex("02" "01000000" "02000000" "03000000" "64" "01" "3412" "0a000000" "01")
    data = dwm.decode_location_data(payload)
    assert data.position == Position(0.001, 0.002, 0.003, 100)
    assert data.distances == (Distance(0x1234, 0.010, 1),)
    assert len(payload) == dwm.location_data_size(LocationDataMode.POSITION_AND_DISTANCES, 1)


def test_empty_value_means_no_data() -> None:
    assert dwm.decode_location_data(b"") == dwm.NO_DATA
    assert dwm.encode_location_data(dwm.NO_DATA) == b""


def test_four_anchor_position_and_distances_truncated_at_default_mtu() -> None:
    data = LocationData.of(Position(1, 2, 0, 100), [Distance(a, 2.5, 100) for a in range(4)])
    full = dwm.encode_location_data(data)
    assert len(full) == 43
    with pytest.raises(TruncatedNotification) as info:
        dwm.decode_location_data(full[: dwm.DEFAULT_ATT_MTU - 3])
    msg = str(info.value)
    assert "MTU" in msg and "distances" in msg and "43" in msg


@pytest.mark.parametrize(
    "payload, fragment",
    [
        (b"\x03", "unknown type byte 3"),
        (bytes.fromhex("01" "01" "0000" "01000000" "64" "ff"), "trailing"),
        (bytes.fromhex("00" + "00" * 13 + "00"), "trailing"),
        (bytes.fromhex("01" "01" "0000" "ffffffff" "64"), "negative distance"),
    ],
)
def test_malformed_values_raise_codec_errors(payload: bytes, fragment: str) -> None:
    with pytest.raises(CodecError, match=fragment):
        dwm.decode_location_data(payload)


mm = st.integers(-(2**31), 2**31 - 1)
positions = st.builds(Position, mm.map(lambda v: v / 1000), mm.map(lambda v: v / 1000),
                      mm.map(lambda v: v / 1000), st.integers(0, 255))
distances = st.builds(Distance, st.integers(0, 0xFFFF), st.integers(0, 2**31 - 1).map(lambda v: v / 1000),
                      st.integers(0, 255))
location_data = st.one_of(
    st.builds(LocationData.of, positions, st.none()),
    st.builds(LocationData.of, st.none(), st.lists(distances, max_size=15)),
    st.builds(LocationData.of, positions, st.lists(distances, max_size=15)),
)


@given(location_data)
def test_round_trip(data: LocationData) -> None:
    assert dwm.decode_location_data(dwm.encode_location_data(data)) == data


@given(location_data, st.data())
def test_every_truncation_is_rejected(data: LocationData, draw: st.DataObject) -> None:
    payload = dwm.encode_location_data(data)
    cut = draw.draw(st.integers(1, len(payload) - 1))
    with pytest.raises(TruncatedNotification):
        dwm.decode_location_data(payload[:cut])


@settings(max_examples=500)
@given(st.binary(max_size=120))
def test_random_bytes_raise_only_codec_errors(payload: bytes) -> None:
    try:
        data = dwm.decode_location_data(payload)
    except CodecError:
        return
    assert dwm.encode_location_data(data) == payload


def test_struct_layout_matches_the_spec() -> None:
    # the layout written out independently with struct, as the firmware documents it
    payload = struct.pack("<B", 2) + struct.pack("<iiiB", -5, 6, 7, 80) + struct.pack("<B", 1)
    payload += struct.pack("<HiB", 0xBEEF, 12345, 99)
    data = dwm.decode_location_data(payload)
    assert data == LocationData.of(Position(-0.005, 0.006, 0.007, 80), [Distance(0xBEEF, 12.345, 99)])


@given(st.builds(dwm.OperationMode, st.sampled_from(["tag", "anchor"]), st.sampled_from(["off", "passive", "active"]),
                 st.sampled_from([1, 2]), st.booleans(), st.booleans(), st.booleans(), st.booleans(),
                 st.booleans(), st.booleans()))
def test_operation_mode_round_trip(mode: dwm.OperationMode) -> None:
    assert dwm.decode_operation_mode(dwm.encode_operation_mode(mode)) == mode


def test_operation_mode_by_hand() -> None:
    # anchor, UWB active, fw1, accelerometer and LED on; initiator
    mode = dwm.decode_operation_mode(bytes([0b1100_1100, 0b1000_0000]))
    assert mode.role == "anchor" and mode.uwb_mode == "active" and mode.initiator
    assert mode.accelerometer and mode.led and not mode.location_engine
    # tag, active, location engine on
    tag = dwm.decode_operation_mode(bytes([0b0100_0000, 0b0010_0000]))
    assert tag.role == "tag" and tag.location_engine and not tag.led
    with pytest.raises(CodecError, match="2 bytes"):
        dwm.decode_operation_mode(b"\x00")
    with pytest.raises(CodecError, match="reserved"):
        dwm.decode_operation_mode(bytes([0b0110_0000, 0]))


def test_location_data_mode_codec() -> None:
    for mode in LocationDataMode:
        assert dwm.decode_location_data_mode(dwm.encode_location_data_mode(mode)) == mode
    with pytest.raises(CodecError, match="unknown value 7"):
        dwm.decode_location_data_mode(b"\x07")


def test_update_rate_and_device_info() -> None:
    assert dwm.decode_update_rate(bytes.fromhex("64000000" "e8030000")) == dwm.UpdateRate(100, 1000)
    info = dwm.DeviceInfo(0xDECA0000_00001A2B, 1, 2, 3, 4, 5, 6)
    raw = dwm.encode_device_info(info)
    assert len(raw) == 29
    assert dwm.decode_device_info(raw).uwb_address == 0x1A2B


@settings(max_examples=300)
@given(st.one_of(location_data.map(dwm.encode_location_data), st.binary(max_size=120),
                 st.lists(st.tuples(st.integers(0, 0xFFFF), st.integers(-(2**31), 2**31 - 1), st.integers(0, 255)),
                          min_size=1, max_size=15).map(
                     lambda rows: bytes([1, len(rows)]) + b"".join(struct.pack("<HiB", *r) for r in rows))),
       st.floats(0.0, 1e6), st.integers(0, 0xFFFF))
def test_decode_ranges_gives_the_rows_of_the_general_decoder_or_leaves_the_value_to_it(
        payload: bytes, t: float, tag: int) -> None:
    rows = dwm.decode_ranges(payload, t, tag)
    try:
        data = dwm.decode_location_data(payload)
    except CodecError:
        assert rows is None  # the general decoder says what is wrong
        return
    if rows is None:  # left to the general decoder: anything but a plain distances value with entries
        assert data.position is not None or not data.addresses
        return
    assert data.position is None and data.mode == LocationDataMode.DISTANCES
    assert rows == [(t, tag, a, d, q) for a, d, q in zip(data.addresses, data.distances_m, data.qualities, strict=True)]
    assert all(type(r) is Range for r in rows)
