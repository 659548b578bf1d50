"""The bridge's own MAVLink encoder (``uwb2mav.mavlink.frames``) against pymavlink's: the same
bytes for every field value (NaN and infinities included), sequence number, system and
component id; pymavlink decodes what it makes; a real link counts its sequence on as pymavlink
does, and a signed link still signs."""

from __future__ import annotations

import math
import struct
import time
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl.vehicle import free_udp_ports
from uwb2mav.mavlink import frames, publisher
from uwb2mav.mavlink.mav import MavLink, mavlink, mavutil
from uwb2mav.mavlink.publisher import (
    Pose,
    ground_station_messages,
    ground_station_payloads,
    pose_message,
    pose_payload,
)
from uwb2mav.solver.localization import Solution

f32 = st.one_of(st.floats(width=32), st.sampled_from([0.0, -0.0, math.nan, math.inf, -math.inf]))
"""Any float32 value: NaN, infinities, signed zeros, subnormals."""
angle = st.floats(width=32, allow_infinity=False)
"""An attitude angle: NaN passes through the quaternion, an infinity stops both encoders there."""
ids = st.tuples(st.integers(0, 255), st.integers(0, 255), st.integers(0, 255))
"""(sequence, system id, component id)."""


def _mav(seq: int, system: int, component: int) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
    mav.seq = seq
    return mav


def _same(a: object, b: object) -> bool:
    """Equal, NaN equal to NaN, element-wise for lists."""
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))  # type: ignore[arg-type]
    if isinstance(a, float) and math.isnan(a):
        return isinstance(b, float) and math.isnan(b)
    return a == b


@st.composite
def poses(draw: st.DrawFn) -> Pose:
    moving = draw(st.booleans())
    return Pose(draw(f32), draw(f32), draw(f32), draw(st.lists(f32, min_size=21, max_size=21)),
                (draw(angle), draw(angle), draw(angle)), draw(st.integers(0, 255)),
                (draw(f32), draw(f32), draw(f32)) if moving else None,
                np.array(draw(st.lists(f32, min_size=9, max_size=9))).reshape(3, 3) if moving else None)


@settings(max_examples=300, deadline=None)
@given(pose=poses(), which=st.sampled_from([("ardupilot", "odometry"), ("px4", "odometry"),
                                            ("ardupilot", "vision_position_estimate")]),
       t=st.integers(0, 2**64 - 1), header=ids)
def test_a_pose_frame_is_pymavlinks_byte_for_byte_and_decodes(pose: Pose, which: tuple[str, str], t: int,
                                                               header: tuple[int, int, int]) -> None:
    profile, kind = which
    mav = _mav(*header)
    with np.errstate(all="ignore"):  # infinities in the velocity rotation
        want = bytes(pose_message(mav, pose, profile, kind, time_usec=t).pack(mav))
        message, payload = pose_payload(pose, profile, kind, time_usec=t)
    got = frames.pack_frame(message, payload, *header)
    assert got == want
    assert frames.pymavlink_frame(mav, message, payload) == want
    decoded = mavlink.MAVLink(None).decode(bytearray(got))
    assert decoded.get_type() == message.name
    assert (decoded.get_seq(), decoded.get_srcSystem(), decoded.get_srcComponent()) == header
    reference = mavlink.MAVLink(None).decode(bytearray(want))
    assert _same(list(decoded.to_dict().values()), list(reference.to_dict().values()))
    assert _same(decoded.x, float(np.float32(pose.north)))


def _outcome(fn: object, *args: object) -> object:
    """``fn(*args)``, or the type of what it raised (a value beyond float32 stops both encoders)."""
    try:
        return fn(*args)  # type: ignore[operator]
    except (OverflowError, struct.error) as exc:
        return type(exc)


@settings(max_examples=300, deadline=None)
@given(xy=st.tuples(f32, f32), cov=st.lists(f32, min_size=4, max_size=4), heading=st.floats(-7.0, 7.0),
       z_up=f32, z_variance=f32, attitude=st.tuples(angle, angle, angle), reset=st.integers(0, 100_000),
       which=st.sampled_from([("ardupilot", "odometry"), ("px4", "odometry"),
                              ("ardupilot", "vision_position_estimate"), ("px4", "vision_position_estimate")]),
       t=st.integers(0, 2**64 - 1), header=ids)
def test_a_frame_pose_packed_from_its_rows_is_pymavlinks(xy: tuple, cov: list, heading: float, z_up: float,
                                                         z_variance: float, attitude: tuple, reset: int,
                                                         which: tuple[str, str], t: int,
                                                         header: tuple[int, int, int]) -> None:
    """``frame_pose_payload`` (the bridge's per-vehicle packer) against the Pose path and pymavlink's
    encoder of the same pose."""
    profile, kind = which
    rows = (list(xy), [cov[:2], cov[2:]])
    pose = publisher.pose_of_row(*rows, heading, z_up, z_variance, attitude, reset)
    message, packer = publisher.frame_pose_payload(profile, kind, heading, z_variance)
    got = _outcome(packer, *rows, z_up, attitude, reset, t)
    via_pose = _outcome(lambda: pose_payload(pose, profile, kind, time_usec=t)[1])
    if isinstance(got, type) or isinstance(via_pose, type):
        assert got == via_pose
        return
    # The same bytes, but for which NaN a non-finite covariance gives: inf - inf is the CPU's
    # default NaN (negative on x86), and of two NaN operands the order of the terms decides
    # which one propagates. A NaN is a NaN to every receiver; the bridge publishes only solved,
    # finite poses.
    assert got == via_pose or (len(got) == len(via_pose) and any(map(math.isnan, message.format.unpack(got)))
                               and _same(list(message.format.unpack(got)), list(message.format.unpack(via_pose))))
    mav = _mav(*header)
    want = _outcome(lambda: bytes(pose_message(mav, pose, profile, kind, time_usec=t).pack(mav)))
    assert frames.pack_frame(message, via_pose, *header) == want
    if got == via_pose:
        assert frames.pack_frame(message, got, *header) == want


@settings(max_examples=150, deadline=None)
@given(xy=st.lists(st.tuples(f32, f32), min_size=1, max_size=8), cov=st.lists(f32, min_size=3, max_size=3),
       flags=st.integers(0, 2**20), rms=f32, frame_t=st.floats(0, 1e6), header=ids,
       clock=st.tuples(st.floats(0, 4e9), st.floats(0, 1e7)),
       health=st.dictionaries(st.text("abcdefghijklmnopqrstuvwxyz_0123456789", min_size=1, max_size=14), f32,
                              max_size=6))
def test_ground_station_frames_are_pymavlinks(xy: list, cov: list, flags: int, rms: float, frame_t: float,
                                              header: tuple[int, int, int], clock: tuple[float, float],
                                              health: dict[str, float]) -> None:
    n = len(xy)
    covs = np.array([[[cov[0], cov[1]], [cov[1], cov[2]]]] * n)
    solution = Solution(np.array(xy, dtype=float), covs, np.full(n, flags), rms, (), np.zeros(0))
    mav = _mav(*header)
    saved = publisher.time
    publisher.time = SimpleNamespace(time=lambda: clock[0], monotonic=lambda: clock[1])  # both read the same clock
    try:
        want = [bytes(m.pack(mav)) for m in ground_station_messages(mav, solution, frame_t, health)]
        got = [frames.pack_frame(m, p, *header) for m, p in ground_station_payloads(solution, frame_t, health)]
    finally:
        publisher.time = saved
    assert len(want) == 2 * n + len(health)
    assert got == want
    for frame in got:
        assert mavlink.MAVLink(None).decode(bytearray(frame)).get_srcSystem() == header[1]


def test_heartbeat_is_pymavlinks() -> None:
    from uwb2mav.mavlink.mav import _HEARTBEAT

    mav = _mav(17, 245, 191)
    want = bytes(mav.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                      mavlink.MAV_STATE_ACTIVE).pack(mav))
    assert frames.pack_frame(frames.HEARTBEAT, _HEARTBEAT, 17, 245, 191) == want


@pytest.mark.parametrize("signed", [False, True])
def test_a_link_sends_them_in_sequence_and_signs_when_keyed(signed: bool) -> None:
    key = bytes(range(32))
    port = free_udp_ports(1)[0]
    peer = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=1)
    if signed:
        peer.setup_signing(key, sign_outgoing=False, allow_unsigned_callback=lambda *_: False)
    link = MavLink(f"udpout:127.0.0.1:{port}", 245, signing_key=key if signed else None)
    pose = Pose(1.0, 2.0, -0.5, [0.01] * 21, (0.1, 0.2, 0.3), 4)
    try:
        link.conn.mav.seq = 254
        for _ in range(3):
            link.send_heartbeat()
            assert link.send_payload(*pose_payload(pose, "ardupilot", "odometry"))
        got = []
        deadline = time.monotonic() + 10.0
        while len(got) < 6 and time.monotonic() < deadline:
            m = peer.recv_msg()
            if m is None:
                time.sleep(0.01)
            elif m.get_type() != "BAD_DATA":
                got.append(m)
        assert [m.get_type() for m in got] == ["HEARTBEAT", "ODOMETRY"] * 3
        assert [m.get_seq() for m in got] == [254, 255, 0, 1, 2, 3]
        assert all(m.get_srcSystem() == 245 and m.get_srcComponent() == 191 for m in got)
        assert all(m._signed == signed for m in got)
        assert got[1].x == pytest.approx(1.0) and got[1].reset_counter == 4
        assert link.stats.sent == 6 and link.conn.mav.total_packets_sent == 6
    finally:
        link.close()
        peer.close()
