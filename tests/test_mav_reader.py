"""The link's own frame reader, its short decode path, arrival times, the LinkHub, and the
stream requests (StreamKeeper) against mock autopilots that handle SET_MESSAGE_INTERVAL as
ArduPilot and PX4 do."""

from __future__ import annotations

import math
import pickle
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl.vehicle import PX4_ONBOARD_STREAMS, Fleet, MockVehicle, free_udp_ports
from tests.test_vehicle import Harness
from uwb2mav.mavlink.mav import LinkHub, MavLink, mavlink, mavutil
from uwb2mav.mavlink.telemetry import VEHICLE_MESSAGES, StreamKeeper, VehicleState, streams_for

from .conftest import wait_until

ACCEPT = frozenset({"ATTITUDE", "LOCAL_POSITION_NED", "HEARTBEAT", "STATUSTEXT", "COMMAND_ACK"})
floats = st.floats(-1e6, 1e6, allow_nan=False, width=32)
u32 = st.integers(0, 2**32 - 1)




@pytest.fixture
def link():
    out = MavLink("udpout:127.0.0.1:9", 245, name="t", accept=ACCEPT)
    yield out
    out.close()


def _messages(mav, draw_values):  # noqa: ANN001
    """Encoded messages of several kinds, some with arrays and strings, some skipped."""
    boot, a, b, c = draw_values
    return [mav.attitude_encode(boot, a, b, c, -a, -b, -c),
            mav.local_position_ned_encode(boot, a, b, c, 0.0, 0.0, 0.0),  # trailing zeros trimmed (MAVLink 2)
            mav.heartbeat_encode(2, 3, 81, boot, 4),
            mav.statustext_encode(4, b"hello"),
            mav.highres_imu_encode(boot, a, b, c, a, b, c, a, b, c, a, b, c, a, 3, 0),
            mav.attitude_quaternion_encode(boot, a, b, c, a, 0.0, 0.0, 0.0, [0.0, 1.0, 2.0, 3.0])]


@settings(max_examples=60, deadline=None)
@given(values=st.tuples(u32, floats, floats, floats), cuts=st.lists(st.integers(1, 400), max_size=8),
       junk=st.binary(max_size=6).filter(lambda b: 0xFD not in b and 0xFE not in b), v1=st.booleans())
def test_frames_cut_anywhere_decode_as_pymavlink_does(values, cuts, junk, v1) -> None:  # noqa: ANN001
    link = MavLink("udpout:127.0.0.1:9", 245, name="t", accept=ACCEPT)
    try:
        _check_frames(link, values, cuts, junk, v1)
    finally:
        link.close()


def _check_frames(link: MavLink, values, cuts, junk, v1) -> None:  # noqa: ANN001
    sender = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    msgs = _messages(sender, values)
    stream = junk.join(bytes(m.pack(sender, force_mavlink1=v1)) for m in msgs)
    got = []
    link._handlers[:] = [got.append]
    edges = sorted({0, len(stream), *(c for c in cuts if c < len(stream))})
    for lo, hi in zip(edges, edges[1:], strict=False):  # a stream transport hands over arbitrary pieces
        link._frames(stream[lo:hi], 123.0)
    reference = mavlink.MAVLink(None)
    want = [reference.decode(bytearray(m.get_msgbuf())) for m in msgs if m.get_type() in ACCEPT]
    assert [m.get_type() for m in got] == [m.get_type() for m in want]
    for mine, theirs in zip(got, want, strict=True):
        assert mine.to_dict() == theirs.to_dict()
        assert vars(mine.get_header()) == vars(theirs.get_header())
        assert mine._timestamp == 123.0
    assert set(link.stats.skipped_ids) == {mavlink.MAVLINK_MSG_ID_HIGHRES_IMU,
                                           mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION}
    assert link.stats.bad_bytes == len(junk) * (len(msgs) - 1)  # every junk run stepped over, no frame lost
    assert not link._rxbuf  # nothing left half-read


def test_a_corrupted_frame_is_rejected_and_the_next_one_still_read(link: MavLink) -> None:
    sender = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    bad = bytearray(sender.attitude_encode(1, 0.1, 0.2, 0.3, 0, 0, 0).pack(sender))
    bad[12] ^= 0x40  # a payload bit: the CRC no longer matches
    good = sender.local_position_ned_encode(5, 1.0, 2.0, -3.0, 0, 0, 0.5).pack(sender)
    got = []
    link._handlers[:] = [got.append]
    link._frames(bytes(bad) + good, 0.0)
    assert [m.get_type() for m in got] == ["LOCAL_POSITION_NED"] and got[0].z == pytest.approx(-3.0)
    assert link.stats.rejected == 1 and link.latest(7, "ATTITUDE") is None


@pytest.mark.parametrize("via", ["poll", "read_due"])
def test_a_datagram_read_late_keeps_its_arrival_time_and_its_age(via: str) -> None:
    """Read by the link itself (``poll``) or by a hub's drain (``read_due``)."""
    port = free_udp_ports(1)[0]
    vehicle = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=3, source_component=1)
    link = MavLink(f"udpout:127.0.0.1:{port}", 245, accept=VEHICLE_MESSAGES)
    state = VehicleState(link, 3)
    hub = LinkHub([link], heartbeat_hz=0.0)
    read = link.poll if via == "poll" else hub.read_due
    try:
        link.send_heartbeat()
        assert wait_until(lambda: vehicle.recv_msg() is not None)

        def stamped() -> bool:  # Linux turns receive time stamps on for the system in a deferred work item
            vehicle.mav.send(vehicle.mav.heartbeat_encode(2, 3, 0, 0, 4))
            time.sleep(0.05)
            read()
            beat = link.latest(3, "HEARTBEAT")
            return beat is not None and time.time() - beat._timestamp > 0.04
        assert wait_until(stamped)
        before = time.time()
        vehicle.mav.send(vehicle.mav.attitude_encode(10, 0.0, 0.0, 1.0, 0, 0, 0))
        after = time.time()  # loopback: the kernel stamps the datagram inside the send
        time.sleep(0.3)  # nobody reads meanwhile: the datagram waits in the socket
        assert read() and link.stats.by_type["ATTITUDE"] == 1
        msg = link.latest(3, "ATTITUDE")
        # the kernel's receive time, not the read's (at least 0.3 s after the send)
        assert msg is not None and before - 0.01 < msg._timestamp < after + 0.01
        assert state.age("ATTITUDE") >= 0.25  # judged from its arrival: not fresh because it was read late
        assert state.attitude_rpy(0.25) is None
    finally:
        link.close()
        vehicle.close()


def test_one_hub_thread_reads_every_link_and_sends_their_heartbeats() -> None:
    ports = free_udp_ports(3)
    peers = [mavutil.mavlink_connection(f"udpin:127.0.0.1:{p}", source_system=k + 1, source_component=1)
             for k, p in enumerate(ports)]
    links = [MavLink(f"udpout:127.0.0.1:{p}", 245, accept=VEHICLE_MESSAGES, name=f"l{k}") for k, p in enumerate(ports)]
    hub = LinkHub(links, heartbeat_hz=5.0).start()
    try:
        beats = [0] * 3

        def heard() -> bool:
            for k, peer in enumerate(peers):
                while (m := peer.recv_msg()) is not None:
                    beats[k] += m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 191
            return min(beats) >= 2
        assert wait_until(heard)
        for k, peer in enumerate(peers):
            peer.mav.send(peer.mav.attitude_encode(k, 0.0, 0.0, float(k), 0, 0, 0))
            peer.mav.send(peer.mav.highres_imu_encode(0, *[0.0] * 13, 0, 0))
        assert wait_until(lambda: all(link.latest(k + 1, "ATTITUDE") is not None and link.stats.skipped >= 1
                                      for k, link in enumerate(links)))
        assert [link.latest(k + 1, "ATTITUDE").yaw for k, link in enumerate(links)] == [0.0, 1.0, 2.0]
        assert not any(link._reader.is_alive() or link._heartbeat for link in links)  # no thread of their own
    finally:
        hub.stop()
        for link in links:
            link.close()
        for peer in peers:
            peer.close()


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_message_interval_rules(flavour: str) -> None:
    h = Harness(flavour, stream_on_request=True)
    ack = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
    try:
        h.send(h.gcs.mav.heartbeat_encode(18, 8, 0, 0, 4))
        h.command(ack, mavlink.MAVLINK_MSG_ID_ATTITUDE, 500)  # below 1 ms
        h.command(ack, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 100_000)
        if flavour == "px4":
            h.command(ack, mavlink.MAVLINK_MSG_ID_HEARTBEAT, -1)
        h.command(ack, mavlink.MAVLINK_MSG_ID_ODOMETRY, 100_000)
        h.run(0.2)
        assert h.v.rates["LOCAL_POSITION_NED"] == pytest.approx(10.0)
        if flavour == "ardupilot":  # GCS_Common.cpp: below 1000 us is 1 ms; no sender for ODOMETRY
            assert h.v.rates["ATTITUDE"] == pytest.approx(1000.0)
            assert h.acks(ack) == [mavlink.MAV_RESULT_ACCEPTED] * 2 + [mavlink.MAV_RESULT_DENIED]
        else:  # mavlink_receiver.cpp: HEARTBEAT refused; ODOMETRY is one of its streams
            assert h.v.rates["ATTITUDE"] == pytest.approx(2000.0)
            assert h.acks(ack) == [mavlink.MAV_RESULT_ACCEPTED] * 2 + [mavlink.MAV_RESULT_FAILED,
                                                                       mavlink.MAV_RESULT_ACCEPTED]
            assert h.v.rates["HEARTBEAT"] == 1.0
        h.received.clear()
        h.command(ack, mavlink.MAVLINK_MSG_ID_ATTITUDE, -1)
        h.command(ack, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 0)  # back to the boot default: none here
        h.run(0.1)
        assert h.acks(ack) == [mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_ACCEPTED]
        h.received.clear()
        h.run(1.2)
        kinds = {m.get_type() for m in h.received}
        assert "ATTITUDE" not in kinds and "LOCAL_POSITION_NED" not in kinds and "HEARTBEAT" in kinds
        assert h.v.rates["LOCAL_POSITION_NED"] == 0.0
    finally:
        h.close()


def test_px4_onboard_streams_are_set_to_the_needed_rates_and_with_quiet_the_rest_stopped() -> None:
    ports = free_udp_ports(2)
    vehicles = [MockVehicle(k + 1, p, "px4", default_streams=PX4_ONBOARD_STREAMS) for k, p in enumerate(ports)]
    fleet = Fleet(vehicles, rate_hz=50.0).start()
    links = {k: MavLink(f"udpout:127.0.0.1:{p}", 245, accept=VEHICLE_MESSAGES, name=f"v{k}")
             for k, p in enumerate(ports)}
    states = {k: VehicleState(link, k + 1) for k, link in links.items()}
    keeper = StreamKeeper(states, {k: streams_for("px4") for k in states}, period_s=0.2, quiet={0: True, 1: False})
    hub = LinkHub(list(links.values())).start()
    keeper.start()
    try:
        needed = streams_for("px4")
        unneeded = set(PX4_ONBOARD_STREAMS) - set(needed) - {"HEARTBEAT"}
        assert wait_until(lambda: all(math.isclose(v.rates.get(n, 0.0), r)
                                      for v in vehicles for n, r in needed.items()), 20.0), [v.rates for v in vehicles]
        assert wait_until(lambda: all(vehicles[0].rates[n] == 0.0 for n in unneeded), 30.0), vehicles[0].rates
        assert all(vehicles[1].rates[n] == PX4_ONBOARD_STREAMS[n] for n in unneeded)  # not quiet: left alone
        assert vehicles[0].rates["HEARTBEAT"] == 1.0
        refused = {m for m, r in keeper.silenced[0].items() if r != mavlink.MAV_RESULT_ACCEPTED}
        assert refused == set()  # every message it skipped was a stream PX4 could stop
        assert links[0].stats.by_type.get("HIGHRES_IMU") is None  # skipped, never decoded
    finally:
        keeper.stop()
        hub.stop()
        fleet.stop()
        for link in links.values():
            link.close()


def test_quiet_streams_from_the_config_file(tmp_path) -> None:  # noqa: ANN001
    from tests.conftest import EXAMPLES
    from uwb2mav.bridge_config import load_bridge_config
    from uwb2mav.errors import ConfigError

    net = (EXAMPLES / "paper-square.toml").resolve()
    text = (f'format = "uwb2mav-bridge"\nversion = 1\nnetwork = "{net}"\nsource = "sim://square"\n'
            '[mavlink]\nquiet_streams = true\n'
            '[[vehicles]]\nnode = 0\nlink = "udpout:127.0.0.1:14551"\n'
            '[[vehicles]]\nnode = 1\nlink = "udpout:127.0.0.1:14552"\nquiet_streams = false\n')
    path = tmp_path / "bridge.toml"
    path.write_text(text)
    config = load_bridge_config(path)
    assert [v.quiet_streams for v in config.vehicles] == [True, False]
    path.write_text(text.replace("quiet_streams = true", 'quiet_streams = "yes"'))
    with pytest.raises(ConfigError, match="quiet_streams"):
        load_bridge_config(path)
    path.write_text(text.replace("quiet_streams = true\n", ""))
    assert [v.quiet_streams for v in load_bridge_config(path).vehicles] == [False, False]  # off unless asked


_PLAIN = sorted(i for i, cls in mavlink.mavlink_map.items()
                if all(n == 1 for n in cls.lengths) and "char" not in cls.fieldtypes)
_RANGES = {"int8_t": (-2**7, 2**7 - 1), "uint8_t": (0, 2**8 - 1), "int16_t": (-2**15, 2**15 - 1),
           "uint16_t": (0, 2**16 - 1), "int32_t": (-2**31, 2**31 - 1), "uint32_t": (0, 2**32 - 1),
           "int64_t": (-2**63, 2**63 - 1), "uint64_t": (0, 2**64 - 1)}


def _value(kind: str) -> st.SearchStrategy:
    if kind in ("float", "double"):
        return st.floats(width=32 if kind == "float" else 64) | st.sampled_from([0.0, -0.0])
    lo, hi = _RANGES[kind]
    return st.integers(lo, hi) | st.just(0)


@st.composite
def _plain_frames(draw):  # noqa: ANN001, ANN202
    """A frame of any message without arrays or strings, random fields (zeros often: MAVLink 2 trims
    trailing zero bytes), header and protocol version, packed by pymavlink."""
    cls = mavlink.mavlink_map[draw(st.sampled_from(_PLAIN))]
    values = {name: draw(_value(kind)) for name, kind in zip(cls.fieldnames, cls.fieldtypes, strict=True)}
    mav = mavlink.MAVLink(None, srcSystem=draw(st.integers(0, 255)), srcComponent=draw(st.integers(0, 255)))
    mav.seq = draw(st.integers(0, 255))
    v1 = cls.id < 256 and draw(st.booleans())
    return bytes(cls(**values).pack(mav, force_mavlink1=v1))


def _same(a, b) -> bool:  # noqa: ANN001
    return type(a) is type(b) and (a == b or (a != a and b != b)) and repr(a) == repr(b)


@settings(max_examples=150, deadline=None)
@given(frame=_plain_frames())
def test_a_light_message_reads_as_pymavlinks_decode_of_the_same_frame(frame: bytes) -> None:
    link = MavLink("udpout:127.0.0.1:9", 245, name="t")
    try:
        got = []
        link._handlers[:] = [got.append]
        link._frames(frame, 42.0)
        (mine,) = got
        theirs = mavlink.MAVLink(None).decode(bytearray(frame))
        assert isinstance(mine, type(theirs)) and type(mine) is not type(theirs)  # the light class
        assert mine.get_type() == theirs.get_type() and mine.get_fieldnames() == theirs.get_fieldnames()
        for name in theirs.get_fieldnames():
            assert _same(getattr(mine, name), getattr(theirs, name)), name
        assert repr(mine.to_dict()) == repr(theirs.to_dict()) and str(mine) == str(theirs)
        assert vars(mine.get_header()) == vars(theirs.get_header())
        for getter in ("get_crc", "get_seq", "get_srcSystem", "get_srcComponent", "get_msgId", "get_signed",
                       "get_link_id", "get_msgbuf", "get_payload"):
            assert getattr(mine, getter)() == getattr(theirs, getter)(), getter
        assert type(mine.get_msgbuf()) is bytearray and mine.get_msgbuf() == bytearray(frame)
        for attr in ("_instances", "_instance_field", "_instance_offset", "_signed", "_link_id"):
            assert getattr(mine, attr) == getattr(theirs, attr), attr
        if not any(v != v for v in theirs.to_dict().values() if isinstance(v, float)):
            assert mine == theirs and theirs == mine
        assert mine._timestamp == 42.0 and link.latest(theirs.get_srcSystem(), theirs.get_type()) is mine
        assert (mine._sys, mine._comp) == (theirs.get_srcSystem(), theirs.get_srcComponent())
        again = pickle.loads(pickle.dumps(mine))
        assert type(again) is type(theirs) and repr(again.to_dict()) == repr(theirs.to_dict())
        assert again._timestamp == 42.0
        assert link.stats.received == 1 and link.stats.rejected == 0
        bad = bytearray(frame)
        bad[-1] ^= 0x01  # the CRC's high byte: the light path checks it as pymavlink does
        link._frames(bytes(bad), 43.0)
        assert link.stats.rejected == 1 and len(got) == 1
    finally:
        link.close()


def test_a_light_message_takes_assignments_as_a_pymavlink_message_does(link: MavLink) -> None:
    sender = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    got = []
    link._handlers[:] = [got.append]
    link._frames(bytes(sender.attitude_encode(5, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0).pack(sender)), 1.0)
    (msg,) = got
    msg.yaw = 2.5
    msg.note = "kept"
    header = mavlink.MAVLink_header(30, srcSystem=9)
    msg._header = header
    assert (msg.yaw, msg.roll, msg.note) == (2.5, pytest.approx(0.1), "kept")
    assert msg.to_dict()["yaw"] == 2.5 and msg.get_header() is header and msg.get_srcSystem() == 9


def test_a_signed_link_leaves_every_frame_to_pymavlink_and_rejects_unsigned_ones() -> None:
    key = bytes(range(32))
    link = MavLink("udpout:127.0.0.1:9", 245, name="signed", signing_key=key)
    try:
        signer = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
        signer.signing.secret_key, signer.signing.sign_outgoing, signer.signing.link_id = key, True, 1
        signer.signing.timestamp = link.conn.mav.signing.timestamp + 1  # pymavlink refuses older ones
        plain = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
        got = []
        link._handlers[:] = [got.append]
        link._frames(bytes(plain.attitude_encode(1, 0.1, 0.2, 0.3, 0, 0, 0).pack(plain)), 1.0)
        assert got == [] and link.stats.rejected == 1  # unsigned: refused, not taken on the light path
        link._frames(bytes(signer.attitude_encode(2, 0.1, 0.2, 0.3, 0, 0, 0).pack(signer)), 2.0)
        (msg,) = got
        assert type(msg) is mavlink.MAVLink_attitude_message and msg.get_signed() and msg.time_boot_ms == 2
        assert link.latest(7, "ATTITUDE") is msg and msg._timestamp == 2.0
    finally:
        link.close()
