"""MAVLink 2 links: one pymavlink connection, a reader, serialised sends, heartbeat.

MAVLINK20 is set before pymavlink is first imported, so every connection of the process
speaks MAVLink 2 with the ardupilotmega dialect (which includes common). pymavlink is not
thread-safe: one thread reads each connection and a lock serialises everything written.

Reading: the link takes the transport's bytes itself (``conn.recv``) and cuts them into
frames by their headers (MAVLink 1: 0xFE, length, seq, system, component, id: 6 + length + 2
bytes; MAVLink 2: 0xFD, length, incompat flags, compat flags, seq, system, component, 3-byte
id: 10 + length + 2 bytes, + 13 when incompat flag 0x01 says signed). Only the message ids in
``accept`` are handed to pymavlink's ``decode`` (CRC, signature, unpacking); the rest an
autopilot streams by default (PX4's onboard mode alone sends some 400 messages a second) are
counted by id and dropped unread. ``LinkHub`` reads several links from one thread, waiting
on all their descriptors at once (``poll``), and sends their heartbeats.

Unsigned frames of a message without arrays or strings (ATTITUDE, LOCAL_POSITION_NED, HEARTBEAT
...) are decoded here into light messages (``_light_class``): the checks pymavlink's ``decode``
makes for them (the X.25 CRC with the message's CRC extra; a payload trimmed of its trailing zeros
padded back), and an object of a subclass of pymavlink's class for the message that reads as the
one ``decode`` builds (fields, ``get_*``, ``to_dict``, ``==``, the header, ``_msgbuf``) but keeps
only the frame and its unpacked payload, the rest made on first use. A link with a signing key,
and every other message, goes through pymavlink's ``decode``.

A message's ``_timestamp`` (time.time(), seconds) is when it arrived: on UDP the kernel's
receive time of its datagram (SO_TIMESTAMP), so neither a reader that waits for a batch nor
one that waits for the interpreter lock makes a height look fresher than it is; on other
transports the time it was read.
"""

from __future__ import annotations

import errno
import logging
import math
import os
import select
import socket
import struct
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

os.environ["MAVLINK20"] = "1"
os.environ.setdefault("MAVLINK_DIALECT", "ardupilotmega")

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from uwb2mav.errors import ConfigError, TransportError  # noqa: E402
from uwb2mav.mavlink.frames import CRC, HEARTBEAT, Message, pack_frame, pymavlink_frame  # noqa: E402

log = logging.getLogger(__name__)

BRIDGE_COMPONENT = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
MessageHandler = Callable[[Any], None]
RECV_BYTES = 65535
"""Bytes asked of the transport per read (one UDP datagram, or what a stream has buffered)."""
_V1, _V2 = mavlink.PROTOCOL_MARKER_V1, mavlink.PROTOCOL_MARKER_V2
_SIGNATURE = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN
_SO_TIMESTAMP = getattr(socket, "SO_TIMESTAMP", 29 if sys.platform.startswith("linux") else None)
"""Linux's SO_TIMESTAMP(_OLD), 29 on every architecture: a struct timeval of two C longs."""
_TIMEVAL = struct.Struct("@ll")
_TIMEVAL_SIZE = _TIMEVAL.size
_SOL_SOCKET = socket.SOL_SOCKET
_Header = mavlink.MAVLink_header
_CRC = getattr(mavlink, "mcrf4xx", None)
"""fastcrc's CRC-16/MCRF4XX (MAVLink's X.25 CRC) as pymavlink uses it; None: pymavlink decodes."""
_LIGHT: dict[int, tuple[type, bytes, Callable[[Any], tuple], int, bytes] | None] = {}
_UNSEEN = object()
_new = object.__new__
_HEARTBEAT = HEARTBEAT.format.pack(0, mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0,
                                   mavlink.MAV_STATE_ACTIVE, 3)
"""The bridge's HEARTBEAT payload (custom_mode 0, type, autopilot, base_mode 0, state, version 3)."""


class _Lazy:
    """An attribute computed from the instance on its first read, then an ordinary instance
    attribute (a non-data descriptor: assigning it works as on any pymavlink message)."""

    __slots__ = ("fn", "name")

    def __init__(self, fn: Callable[[Any], Any]) -> None:
        self.fn = fn
        self.name = fn.__name__

    def __get__(self, obj: Any, owner: Any = None) -> Any:
        if obj is None:
            return self
        value = obj.__dict__[self.name] = self.fn(obj)
        return value


def _header_of(msg: Any) -> Any:
    f = msg._frame
    if f[0] == _V2:
        return _Header(f[7] | f[8] << 8 | f[9] << 16, f[2], f[3], f[1], f[4], f[5], f[6])
    return _Header(f[5], 0, 0, f[1], f[2], f[3], f[4])


def _msgbuf_of(msg: Any) -> bytearray:
    return bytearray(msg._frame)


def _payload_of(msg: Any) -> bytearray:
    return bytearray(msg._frame)[6:-2]


_header_of.__name__, _msgbuf_of.__name__, _payload_of.__name__ = "_header", "_msgbuf", "_payload"


def _reduce(msg: Any) -> tuple:
    """Pickling and copying: as pymavlink's own decode of the frame, with its arrival time."""
    return _redecoded, (bytes(msg._frame), getattr(msg, "_timestamp", None))


def _redecoded(frame: bytes, stamp: float | None) -> Any:
    msg = mavlink.MAVLink(None).decode(bytearray(frame))
    if stamp is not None:
        msg._timestamp = stamp
    return msg


def _field(index: int, name: str) -> property:
    """A field of a light message: item ``index`` of its unpacked payload (``_v``)."""
    def get(msg: Any) -> Any:
        return msg._v[index]

    def put(msg: Any, value: Any) -> None:
        v = msg._v
        msg._v = (*v[:index], value, *v[index + 1:])
    return property(get, put, doc=f"{name} (as pymavlink's decode sets it)")


def _light_class(cls: type) -> type:
    """A subclass of pymavlink's message class ``cls`` whose instances the link builds from a
    received frame without ``__init__``: the fields read from the unpacked payload (``_v``), the
    attributes pymavlink's ``__init__`` and ``decode`` set that are the same for every message of
    the type as class attributes, the header, ``_msgbuf`` and ``_payload`` made from the frame on
    first use (``_frame``). Everything pymavlink's decode would give (fields, ``get_*``,
    ``to_dict``, ``==``, the header's attributes) reads the same; ``_sys``/``_comp`` are the
    sender's system and component ids. Pickled or copied, it becomes pymavlink's own message."""
    order = list(cls.orders)
    ns: dict[str, Any] = {
        "__slots__": ("_v", "_frame", "_crc", "_timestamp", "_sys", "_comp"), "__module__": __name__,
        "_fieldnames": cls.fieldnames, "_type": cls.msgname, "_signed": False, "_link_id": None,
        "_instances": None, "_instance_field": cls.instance_field, "_instance_offset": cls.instance_offset,
        "_header": _Lazy(_header_of), "_msgbuf": _Lazy(_msgbuf_of), "_payload": _Lazy(_payload_of),
        "__reduce__": _reduce}
    for i, name in enumerate(cls.fieldnames):
        ns[name] = _field(order[i], name)
    return type(cls.__name__, (cls,), ns)


def _light_entry(msg_id: int) -> tuple[type, bytes, Callable[[Any], tuple], int, bytes] | None:
    """(light class, CRC extra byte, payload unpacker, payload size, as many zero bytes) of a message decoded here;
    None for one with arrays or strings, unknown, or without fastcrc (pymavlink's decode)."""
    if msg_id not in _LIGHT:
        cls = mavlink.mavlink_map.get(msg_id)
        plain = (cls is not None and _CRC is not None and all(n == 1 for n in cls.lengths)
                 and "char" not in cls.fieldtypes
                 and not any(callable(getattr(mavlink.MAVLink_message, n, None)) or n.startswith("_")
                             for n in cls.fieldnames))
        _LIGHT[msg_id] = (_light_class(cls), bytes((cls.crc_extra,)), cls.unpacker.unpack, cls.unpacker.size,
                          bytes(cls.unpacker.size)) if plain else None
    return _LIGHT[msg_id]


def message_ids(names: Any) -> frozenset[int]:
    """The MAVLink message ids of message names ("ATTITUDE", ...); ValueError for an unknown name."""
    ids = set()
    for name in names:
        msg_id = getattr(mavlink, f"MAVLINK_MSG_ID_{name}", None)
        if msg_id is None:
            raise ValueError(f"no MAVLink message {name!r}")
        ids.add(int(msg_id))
    return frozenset(ids)


def load_signing_key(path: str | Path) -> bytes:
    """A 32-byte MAVLink 2 signing key: a raw 32-byte file, or 64 hex digits as text."""
    raw = Path(path).read_bytes()
    text = raw.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    if len(raw) == 32:
        return raw
    raise ConfigError(str(path), "signing_key", "a file of 32 raw bytes or 64 hex digits")


def command_name(command: int) -> str:
    """MAV_CMD_... name of a command id (the number when unknown)."""
    entry = mavlink.enums["MAV_CMD"].get(int(command))
    return entry.name if entry is not None else str(command)


def result_name(result: int | None) -> str:
    """MAV_RESULT_... name of an ACK result; "no ACK" for None."""
    if result is None:
        return "no ACK"
    entry = mavlink.enums["MAV_RESULT"].get(int(result))
    return entry.name if entry is not None else str(result)


@dataclass
class LinkStats:
    sent: int = 0
    send_errors: int = 0
    received: int = 0
    rejected: int = 0
    """Messages from system ids outside the allow-list, or failing the signature check."""
    last_rx: float = 0.0
    by_type: dict[str, int] = field(default_factory=dict)
    skipped: int = 0
    """Frames dropped undecoded: their message id is not in the link's ``accept``."""
    skipped_ids: dict[int, int] = field(default_factory=dict)
    """Per message id: frames skipped (what the peer streams that nobody here reads)."""
    bad_bytes: int = 0
    """Bytes between frames that start no frame (line noise, a resynchronisation)."""


class MavLink:
    """One point-to-point MAVLink connection.

    ``url`` is a pymavlink connection string (udpout:host:port, udpin:host:port, tcp:host:port,
    /dev/ttyUSB0,57600 ...). Messages from system ids not in ``allow_sysids`` (when given) are
    dropped and counted. With ``signing_key``, outgoing messages are signed and unsigned or
    badly signed incoming ones are rejected. ``accept``: the message names decoded (None:
    all); others are skipped unread, and so never checked for their signature or system id.
    """

    def __init__(self, url: str, source_system: int, source_component: int = BRIDGE_COMPONENT,
                 signing_key: bytes | None = None, allow_sysids: set[int] | None = None,
                 name: str = "", accept: Any = None) -> None:
        self.url = url
        self.name = name or url
        self.source_system = source_system
        self.source_component = source_component
        self.allow_sysids = allow_sysids
        self.stats = LinkStats()
        self.accept: frozenset[int] | None = None if accept is None else message_ids(accept)
        self._rxbuf = bytearray()
        self._clock = (time.monotonic(), time.time())
        """(time.monotonic(), time.time()) taken together when the current read began (``poll``, a
        hub's drain): the clocks of ``last_rx`` and of ``VehicleState``'s arrival times, read
        once per read instead of once per message."""
        self._lock = threading.Lock()
        self._handlers: list[MessageHandler] = []
        self._latest: dict[tuple[int, str], Any] = {}
        self._acks: dict[tuple[int, int], Any] = {}
        self._ack_cond = threading.Condition()
        self._stop = threading.Event()
        try:
            self.conn = mavutil.mavlink_connection(url, source_system=source_system,
                                                   source_component=source_component, autoreconnect=True)
        except Exception as exc:  # pymavlink raises OSError, SerialException, ValueError...
            raise TransportError(f"MAVLink link {url}: cannot open ({exc})") from None
        if signing_key is not None:
            self.conn.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=None)
        self._signing = self.conn.mav.signing
        self._udp = None
        """The UDP socket read with its kernel receive times (None: read through pymavlink)."""
        if isinstance(self.conn, mavutil.mavudp) and _SO_TIMESTAMP is not None and hasattr(self.conn.port, "recvmsg"):
            try:
                self.conn.port.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMP, 1)
                self._udp = self.conn.port
            except OSError:
                pass
        self._peers = self._udp is not None and (self.conn.udp_server or self.conn.broadcast)
        """A udpin link keeps who spoke (its clients), a broadcast one the last sender (until it sends), as
        pymavlink does; any other UDP link keeps no peer."""
        self._reader = threading.Thread(target=self._read_loop, name=f"mav-{self.name}", daemon=True)
        self._heartbeat: threading.Thread | None = None

    @property
    def mav(self) -> Any:
        return self.conn.mav

    def start(self, heartbeat_hz: float = 1.0, heartbeat: Callable[[], None] | None = None,
              reader: bool = True) -> MavLink:
        """Start this link's own reader thread (unless ``reader`` is False: a ``LinkHub`` reads
        it) and heartbeat thread (``heartbeat_hz`` 0: none)."""
        if reader:
            self._reader.start()
        if heartbeat_hz > 0:
            beat = heartbeat or self.send_heartbeat
            self._heartbeat = threading.Thread(target=self._beat, args=(beat, 1.0 / heartbeat_hz),
                                               name=f"hb-{self.name}", daemon=True)
            self._heartbeat.start()
        return self

    def on_message(self, handler: MessageHandler) -> None:
        self._handlers.append(handler)

    def latest(self, sysid: int, msg_type: str) -> Any:
        """The last message of ``msg_type`` received from ``sysid`` (None before any)."""
        return self._latest.get((sysid, msg_type))

    def send(self, msg: Any) -> bool:
        """Send one message; a dead peer is counted, never raised."""
        with self._lock:
            try:
                self.conn.mav.send(msg)
            except OSError as exc:
                self.stats.send_errors += 1
                log.debug("%s: send failed: %s", self.name, exc)
                return False
        self.stats.sent += 1
        return True

    def send_payload(self, message: Message, payload: bytes) -> bool:
        """Send one message given as its packed payload (``frames``): the frame pymavlink's
        ``send`` would write, built by ``frames.pack_frame`` (by pymavlink on a signed link),
        with the link's sequence counted on as pymavlink counts it; a dead peer is counted, never
        raised. On a plain ``udpout`` link the frame goes to the socket's ``sendto`` as
        ``mavudp.write`` would send it (which also drops a socket error), without the call."""
        with self._lock:
            mav = self.conn.mav
            try:
                if CRC is None or mav.signing.sign_outgoing:
                    buf = pymavlink_frame(mav, message, payload)
                else:
                    buf = pack_frame(message, payload, mav.seq, mav.srcSystem, mav.srcComponent)
                out = mav.file
                if out.__class__ is mavutil.mavudp and not out.udp_server and not out.broadcast \
                        and out.destination_addr[0] == out.resolved_destination_addr:
                    try:
                        out.port.sendto(buf, out.destination_addr)
                    except OSError:
                        pass
                else:
                    out.write(buf)
            except OSError as exc:
                self.stats.send_errors += 1
                log.debug("%s: send failed: %s", self.name, exc)
                return False
            mav.seq = (mav.seq + 1) % 256
            mav.total_packets_sent += 1
            mav.total_bytes_sent += len(buf)
        self.stats.sent += 1
        return True

    def command(self, target_system: int, command: int, params: list[float] | tuple[float, ...] = (),
                target_component: int = 1, timeout_s: float = 1.0, attempts: int = 3) -> int | None:
        """Send COMMAND_LONG ``command`` and wait for its COMMAND_ACK; return the MAV_RESULT.

        Re-sent (with ``confirmation`` counting up, as the MAVLink command protocol asks) when
        no ACK arrives within ``timeout_s``; MAV_RESULT_IN_PROGRESS extends the wait. None when
        no ACK came after ``attempts`` sends. A result other than ACCEPTED is logged with the
        link name and the command's name.
        """
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        key = (target_system, int(command))
        for attempt in range(attempts):
            with self._ack_cond:
                self._acks.pop(key, None)
            self.send(self.mav.command_long_encode(target_system, target_component, command, attempt, *p))
            deadline = time.monotonic() + timeout_s
            with self._ack_cond:
                while True:
                    ack = self._acks.pop(key, None)
                    if ack is not None and int(ack.result) == mavlink.MAV_RESULT_IN_PROGRESS:
                        deadline = time.monotonic() + timeout_s
                        ack = None
                    if ack is not None:
                        result = int(ack.result)
                        if result != mavlink.MAV_RESULT_ACCEPTED:
                            log.warning("%s: system %d refused %s: %s", self.name, target_system,
                                        command_name(command), result_name(result))
                        return result
                    left = deadline - time.monotonic()
                    if left <= 0 or self._stop.is_set():
                        break
                    self._ack_cond.wait(left)
        log.warning("%s: system %d: no COMMAND_ACK for %s after %d tries", self.name, target_system,
                    command_name(command), attempts)
        return None

    def request_interval(self, target_system: int, message_id: int, rate_hz: float,
                         timeout_s: float = 1.0) -> int | None:
        """MAV_CMD_SET_MESSAGE_INTERVAL: ask ``target_system`` for ``message_id`` at ``rate_hz``."""
        interval_us = 1e6 / rate_hz if rate_hz > 0 else -1.0
        return self.command(target_system, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (message_id, interval_us),
                            timeout_s=timeout_s)

    def send_heartbeat(self) -> None:
        """The bridge's HEARTBEAT (an onboard controller, no autopilot, active; MAVLink version 3)."""
        self.send_payload(HEARTBEAT, _HEARTBEAT)

    def _beat(self, beat: Callable[[], None], period: float) -> None:
        while not self._stop.is_set():
            beat()
            self._stop.wait(period)

    def _read_loop(self) -> None:
        while not self._stop.is_set():
            if self.conn.fd is None:  # no descriptor to wait on (a serial port on Windows)
                time.sleep(0.01)
            else:
                try:
                    select.select([self.conn.fd], [], [], 0.2)
                except (OSError, ValueError) as exc:
                    log.debug("%s: wait failed: %s", self.name, exc)
                    time.sleep(0.05)
                    continue
            self.poll()

    def poll(self, max_reads: int = 64) -> int:
        """Read what the transport has now (up to ``max_reads`` reads, without waiting for data)
        and handle every complete frame in it; the reads made. One thread reads a link."""
        self._clock = (time.monotonic(), time.time())
        if self._udp is not None:
            return self._poll_udp(max_reads)
        reads = 0
        while reads < max_reads:
            try:
                data, arrived = self.conn.recv(RECV_BYTES), time.time()
            except (OSError, ValueError) as exc:
                log.debug("%s: receive failed: %s", self.name, exc)
                time.sleep(0.05)
                break
            if not data:
                break
            reads += 1
            self._frames(data, arrived)
        return reads

    def _poll_udp(self, max_reads: int) -> int:
        """``poll`` of a UDP link: ``_read_datagram`` until nothing waits or ``max_reads``."""
        reads = 0
        while reads < max_reads and self._read_datagram():
            reads += 1
        return reads

    def _read_datagram(self) -> bool:
        """Read one datagram of a UDP link (without waiting) with its kernel receive time, keeping
        pymavlink's record of its peers as ``mavudp.recv`` does (a udpin link answers whoever spoke
        last), and handle its frames; whether one was read. A datagram that is one whole frame
        (what autopilots send) is handled without the frame cutter's buffer; anything else goes
        through ``_frames``."""
        try:
            data, anc, _, addr = self._udp.recvmsg(RECV_BYTES, 64)
        except (BlockingIOError, ConnectionRefusedError):
            return False
        except OSError as exc:
            if exc.errno not in (errno.EAGAIN, errno.EWOULDBLOCK, errno.ECONNREFUSED):
                log.debug("%s: receive failed: %s", self.name, exc)
                time.sleep(0.05)
            return False
        if not data:
            return False
        if self._peers:
            conn = self.conn
            if conn.udp_server:
                conn.clients.add(addr)
                conn.clients_last_alive[addr] = time.time()
            elif conn.broadcast:  # until pymavlink's first write settles on the peer
                conn.last_address = addr
        n = len(data)
        total = msg_id = -1
        if n >= 12 and not self._rxbuf:
            magic = data[0]
            if magic == _V2:
                total = 12 + data[1] + (_SIGNATURE if data[2] & 1 else 0)
                msg_id = data[7] | data[8] << 8 | data[9] << 16
            elif magic == _V1:
                total = 8 + data[1]
                msg_id = data[5]
        if total == n and self.accept is not None and msg_id not in self.accept:  # the common skip: no clock
            stats = self.stats
            stats.skipped += 1
            stats.skipped_ids[msg_id] = stats.skipped_ids.get(msg_id, 0) + 1
            return True
        if anc:  # SO_TIMESTAMP, the only one asked for
            level, kind, value = anc[0]
            if kind == _SO_TIMESTAMP and level == _SOL_SOCKET and len(value) >= _TIMEVAL_SIZE:
                sec, usec = _TIMEVAL.unpack_from(value)
                arrived = sec + usec * 1e-6
            else:
                arrived = time.time()
        else:
            arrived = time.time()
        if total == n:
            self._decoded(data, arrived, msg_id)
        else:
            self._frames(data, arrived)
        return True

    def _frames(self, data: bytes | bytearray | str, arrived: float) -> None:
        buf = self._rxbuf
        buf += data.encode("latin-1") if isinstance(data, str) else data
        accept, stats = self.accept, self.stats
        i, n = 0, len(buf)
        while i < n:
            magic = buf[i]
            if magic == _V2:
                if n - i < 10:
                    break
                total = 12 + buf[i + 1] + (_SIGNATURE if buf[i + 2] & 1 else 0)
                msg_id = buf[i + 7] | buf[i + 8] << 8 | buf[i + 9] << 16
            elif magic == _V1:
                if n - i < 6:
                    break
                total = 8 + buf[i + 1]
                msg_id = buf[i + 5]
            else:
                nxt = min((k for k in (buf.find(_V2, i + 1), buf.find(_V1, i + 1)) if k >= 0), default=n)
                stats.bad_bytes += nxt - i
                i = nxt
                continue
            if n - i < total:
                break
            if accept is None or msg_id in accept:
                self._decoded(buf[i:i + total], arrived, msg_id)
            else:
                stats.skipped += 1
                stats.skipped_ids[msg_id] = stats.skipped_ids.get(msg_id, 0) + 1
            i += total
        del buf[:i]

    def _decoded(self, frame: bytes | bytearray, arrived: float, msg_id: int) -> None:
        """Decode one whole frame and hand it on: an unsigned frame of a message without arrays or
        strings on a link without a signing key as a light message (``_light_class``: the X.25 CRC
        with the message's CRC extra checked as pymavlink's ``decode`` checks it, a payload trimmed
        of its trailing zeros padded back), anything else by pymavlink's ``decode``; a frame failing
        its checks is counted as rejected; then ``_dispatch`` (this runs per message)."""
        entry = _LIGHT.get(msg_id, _UNSEEN)
        if entry is _UNSEEN:
            entry = _light_entry(msg_id)
        stats = self.stats
        v2 = frame[0] == _V2
        if entry is not None and not (v2 and frame[2] & 1) and self._signing.secret_key is None:
            light, extra, unpack, size, zeros = entry
            crc = frame[-2] | frame[-1] << 8
            if _CRC(extra, _CRC(frame[1:-2], 0xFFFF)) != crc:
                stats.rejected += 1
                log.debug("%s: bad frame: CRC of message %d", self.name, msg_id)
                return
            msg = _new(light)
            if v2:
                payload = frame[10:-2]
                msg._sys = sysid = frame[5]
                msg._comp = frame[6]
            else:
                payload = frame[6:-2]
                msg._sys = sysid = frame[3]
                msg._comp = frame[4]
            if len(payload) != size:  # MAVLink 2 trims trailing zeros; extensions may be missing
                payload = payload[:size] if len(payload) > size else payload + zeros[len(payload):]
            msg._v = unpack(payload)
            msg._frame = frame
            msg._crc = crc
            msg._timestamp = arrived
            self._dispatch(msg, sysid, light._type)
            return
        try:
            msg = self.conn.mav.decode(bytearray(frame))
        except mavlink.MAVError as exc:  # CRC, length, signature
            stats.rejected += 1
            log.debug("%s: bad frame: %s", self.name, exc)
            return
        if msg is not None:
            msg._timestamp = arrived
            self._dispatch(msg)

    def _dispatch(self, msg: Any, sysid: int | None = None, kind: str | None = None) -> None:
        """Hand on a decoded message (from system ``sysid``, of type ``kind``: None, from the message,
        which then gets the ``_sys``/``_comp`` of a light message): the allow-list, the stats,
        ``latest``, a COMMAND_ACK's waiters, the handlers."""
        stats = self.stats
        if kind is None:  # decoded by pymavlink, maybe by a reader of its own: the clocks taken now
            self._clock = (time.monotonic(), time.time())
            kind = msg._type
            if kind == "BAD_DATA":
                stats.rejected += 1
                return
            header = msg._header
            msg._sys = sysid = header.srcSystem
            msg._comp = header.srcComponent
        if self.allow_sysids is not None and sysid not in self.allow_sysids:
            stats.rejected += 1
            return
        stats.received += 1
        stats.last_rx = self._clock[0]
        by_type = stats.by_type
        by_type[kind] = by_type.get(kind, 0) + 1
        self._latest[(sysid, kind)] = msg
        if kind == "COMMAND_ACK":
            with self._ack_cond:
                self._acks[(sysid, int(msg.command))] = msg
                self._ack_cond.notify_all()
        for handler in self._handlers:
            handler(msg)

    @property
    def badsig_count(self) -> int:
        return int(self.conn.mav.signing.badsig_count)

    def close(self) -> None:
        self._stop.set()
        if self._reader.is_alive():
            self._reader.join(timeout=1.0)
        if self._heartbeat is not None and self._heartbeat.is_alive():
            self._heartbeat.join(timeout=1.5)
        with self._lock:
            try:
                self.conn.close()
            except OSError:
                pass


def _poll_waiter(fds: list[int]) -> Callable[[float], list[int]]:
    """Wait up to ``timeout_s`` for any of ``fds`` to be readable; the readable ones (a closed
    descriptor raises, as ``select`` does, so the hub takes the descriptors anew)."""
    poller = select.poll()
    for fd in fds:
        poller.register(fd, select.POLLIN)
    bad = select.POLLNVAL

    def wait(timeout_s: float) -> list[int]:
        ready = poller.poll(timeout_s * 1000.0)
        if any(event & bad for _, event in ready):
            raise OSError(errno.EBADF, "a descriptor was closed")
        return [fd for fd, _ in ready]
    return wait


def _ready_now(fds: list[int]) -> Callable[[int], list[tuple[int, int]]]:
    """What the hub's drains ask: the (descriptor, events) ready now among ``fds``, called with
    a timeout of 0 ms (a ``select.poll`` object's ``poll``; ``select.select`` where there is none)."""
    if hasattr(select, "poll"):
        poller = select.poll()
        for fd in fds:
            poller.register(fd, select.POLLIN)
        return poller.poll

    def ready(timeout_ms: int) -> list[tuple[int, int]]:
        return [(fd, 1) for fd in select.select(fds, [], [], timeout_ms / 1000.0)[0]]
    return ready


_NVAL = getattr(select, "POLLNVAL", 0x20)


def _select_waiter(fds: list[int]) -> Callable[[float], list[int]]:
    """``_poll_waiter`` on ``select.select`` (platforms without ``poll``)."""
    def wait(timeout_s: float) -> list[int]:
        return select.select(fds, [], [], timeout_s)[0]
    return wait


class LinkHub:
    """Reads several links from one thread (``poll`` over their descriptors, each drained
    when readable: ``_drain``) and sends their heartbeats at ``heartbeat_hz``: one thread instead of two
    a link. It wakes at most once per ``batch_s`` (seconds) and then takes everything that
    arrived meanwhile, so its cost follows that rate and not the vehicles' message rate: on a
    busy machine a wake-up costs several hundred microseconds of CPU (cold caches; a bare
    50 ms sleep alone costs some 75 us of CPU a wake-up on the 2-core benchmark machine), far
    more than the few messages it reads (4 vehicles at 36 messages a second: 2.2 % of a core at
    10 ms, 0.8-1.0 % at 50 ms, ``bench_bridge``). A message waits at most ``batch_s`` to be
    read and keeps its arrival time (``MavLink`` docstring), by which its age is judged
    (``VehicleState``) and a height carried (``Bridge.node_heights``). Reading what waits at
    each frame instead would keep the attitudes up to 50 ms fresher but puts the decoding in
    the frame's latency (CPU p50 +0.2 ms in ``bench_bridge``). A link without a descriptor (a
    serial port on Windows) gets its own reader thread.

    A thread that wakes often anyway (the bridge's loop, after each batch of ranges and each
    idle wait of its source, so at least every 50 ms) can lend its wake-ups: ``read_due`` drains
    what waits on the links at every call, after the frame's poses went out; while someone does
    (after the start-up), the hub's thread stands by (it wakes only for the heartbeats and to
    check, every ``STANDBY_S``, that the help goes on), so the links cost no wake-ups of their
    own (``bench_bridge``). A message then waits at most one of the loop's wake-ups (some 25 ms
    at 4 tags x 10 Hz) to be read, and keeps its arrival time. Draining only every ``batch_s``
    on the loop's wake-ups (up to 75 ms) doubled the demo mission's final formation error
    (4.5 -> 9-15 cm, ``tests/test_demo.py``): the flight places each vehicle by its latest
    LOCAL_POSITION_NED and that message's offset from the bridge's last pose. One lock keeps a link
    read by one thread at a time; ``read_due`` never waits for it."""

    STARTUP_S = 5.0
    """Until every link has heard something, or for this long (seconds), the hub reads each
    datagram as it comes: the vehicles are heard as soon as with a thread a link."""
    STANDBY_S = 0.25
    """The hub's thread reads again itself when nobody called ``read_due`` for this long (seconds)."""
    ROUNDS = 64
    """At most this many datagrams are read from one link per drain (``MavLink.poll``'s ``max_reads``)."""

    def __init__(self, links: list[MavLink], heartbeat_hz: float = 1.0, batch_s: float = 0.05) -> None:
        self.links = list(links)
        self.heartbeat_hz = heartbeat_hz
        self.batch_s = batch_s
        self.wakeups = 0
        """Wake-ups of the hub's own thread."""
        self.lent = 0
        """Drains done by ``read_due`` (another thread's wake-ups)."""
        self.drains = 0
        """Drains done by the hub's own thread."""
        self.started = math.inf
        """time.monotonic() when the hub's thread started (``STARTUP_S`` counts from it)."""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mav-hub", daemon=True)
        self._read_lock = threading.Lock()
        self._last_read = -math.inf
        self._last_offer = -math.inf
        self._fds: tuple[int | None, ...] | None = None
        self._fixed = False
        self._by_fd: dict[int, MavLink] = {}
        self._ready: Callable[[int], list[tuple[int, int]]] = _ready_now([])
        self._hub_wait_on: Callable[[float], list[int]] = _select_waiter([])

    @property
    def _all_heard(self) -> bool:
        return all(link.stats.received for link in self.links)

    def start(self) -> LinkHub:
        for link in self.links:
            link.start(heartbeat_hz=0, reader=link.conn.fd is None)
        self._thread.start()
        return self

    def _descriptors(self) -> None:
        """The wait sets (one for drains, one for the hub's own waits: a ``poll`` object serves
        one thread at a time), taken anew when a link's descriptor changed (first, or a
        reconnect). A UDP socket keeps its descriptor for the link's life: with only UDP links the
        sets are kept until a wait fails. Under the read lock."""
        if self._fds is not None and self._fixed:
            return
        current = tuple(link.conn.fd for link in self.links)
        if current != self._fds:
            self._fds = current
            self._by_fd = {link.conn.fd: link for link in self.links if link.conn.fd is not None}
            self._fixed = all(link._udp is not None for link in self.links)
            fds = list(self._by_fd)
            waiter = _poll_waiter if hasattr(select, "poll") else _select_waiter
            self._ready, self._hub_wait_on = _ready_now(fds), waiter(fds)

    def _drain(self, now: float | None = None) -> None:
        """Read every link that has something waiting (without waiting). Under the read lock.

        In rounds: one wait over every descriptor, then one datagram from each ready UDP link (a
        stream link reads all it has, in the first round only), until nothing is ready (or
        ``ROUNDS`` rounds): one ``poll`` a round instead of a read that fails with EAGAIN per
        ready link. A link whose read gets nothing is left out for the rest of the drain. ``now``:
        time.monotonic() just taken (the clocks are read once per drain, ``MavLink._clock``)."""
        if self._fds is None or not self._fixed:
            self._descriptors()
        by_fd, ready_now = self._by_fd, self._ready
        clock = (time.monotonic() if now is None else now, time.time())
        idle: set[int] | None = None
        for rounds in range(self.ROUNDS):
            try:
                ready = ready_now(0)
            except (OSError, ValueError) as exc:  # a descriptor closed under us (a TCP reconnect)
                log.debug("mav-hub: wait failed: %s", exc)
                self._fds = None
                ready = [] if rounds else [(fd, _NVAL) for fd in by_fd]
            if not ready:
                break
            read = False
            for fd, events in ready:
                link = by_fd[fd]
                link._clock = clock
                if events & _NVAL or link._udp is None:  # closed: the link's own read reconnects it
                    if events & _NVAL:
                        self._fds = None
                    if not rounds:
                        link.poll()
                elif (idle is None or fd not in idle) and link._read_datagram():
                    read = True
                else:
                    idle = idle or set()
                    idle.add(fd)
            if not read:
                break
        self._last_read = clock[0]

    def read_due(self) -> bool:
        """Drain what waits on the links now (from a thread that is awake anyway; never waits
        for data nor for the hub's thread), and tell the hub's thread to stand by; whether it read."""
        now = time.monotonic()
        self._last_offer = now
        if not self._read_lock.acquire(False):  # positional: no keyword parsing on this per-frame call
            return False
        try:
            self.lent += 1
            self._drain(now)
        finally:
            self._read_lock.release()
        return True

    def _run(self) -> None:
        """Wait on every descriptor (a ``select.poll`` set kept while the descriptors stay the same),
        drain the ready links, then sleep ``batch_s`` (a plain sleep: ``stop`` waits for it) so the
        next wake-up takes what arrived meanwhile; stand by while ``read_due`` is called."""
        period = 1.0 / self.heartbeat_hz if self.heartbeat_hz > 0 else None
        started = next_beat = self.started = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if period is not None and now >= next_beat:
                for link in self.links:
                    link.send_heartbeat()
                next_beat = max(next_beat + period, now)
                now = time.monotonic()
            self.wakeups += 1
            settled = self._all_heard or now - started > self.STARTUP_S  # until then every datagram as it comes
            if settled and now - self._last_offer < self.STANDBY_S:  # another thread drains the links
                until = self._last_offer + self.STANDBY_S
                time.sleep(max(min(until, next_beat) - now, 0.001) if period is not None else until - now)
                continue
            wait = 0.2 if period is None else min(0.2, max(next_beat - now, 0.0))
            with self._read_lock:
                self._descriptors()
                wait_on = self._hub_wait_on
            try:
                ready = wait_on(wait)
            except (OSError, ValueError) as exc:  # a descriptor closed under us (a TCP reconnect)
                log.debug("mav-hub: wait failed: %s", exc)
                with self._read_lock:
                    self._fds = None
                self._stop.wait(0.05)
                continue
            if ready:
                with self._read_lock:
                    self.drains += 1
                    self._drain()
                if self.batch_s > 0 and settled:
                    time.sleep(self.batch_s)

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)
