"""MAVLink 2 frames of the bridge's own outgoing messages, without pymavlink's message objects.

pymavlink's ``<name>_encode`` and ``MAVLink.send`` build a message object, call its ``pack``
(every field by name), trim the payload's trailing zeros (MAVLink 2), build a header object
and run the X.25 CRC through a wrapper object: some 25 us an ODOMETRY on a warm core, several
times that on a cold one. Here the caller packs the payload with the message class's own
``struct`` format in wire order (``payload``: the same format, so the same bytes, NaN and
infinities included), and ``pack_frame`` does what ``MAVLink_message._pack`` does with it: the
trimming (at least one byte kept), the 10-byte header with the link's sequence, system and
component ids, and the CRC-16/MCRF4XX (fastcrc, as pymavlink uses it) over header and payload
followed by the message's CRC_EXTRA byte. A signed link, or a pymavlink without fastcrc, goes
through pymavlink's ``_pack`` instead (``MavLink.send_payload``; no send callback is called).
The dialect is the one ``mav`` uses (MAVLink 2, ardupilotmega), imported here directly so that
``mav`` can import this module.
"""

from __future__ import annotations

import struct
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

CRC = getattr(mavlink, "mcrf4xx", None)
"""fastcrc's CRC-16/MCRF4XX as pymavlink imports it; None: every frame through pymavlink."""
_HEADER = struct.Struct("<BBBBBBBHB")
_CRC16 = struct.Struct("<H")


class Message:
    """What ``pack_frame`` needs of a pymavlink message class: id, name, CRC_EXTRA, payload format."""

    __slots__ = ("id", "id_low", "id_high", "name", "extra", "format", "size")

    def __init__(self, cls: Any) -> None:
        self.id: int = cls.id
        self.id_low, self.id_high = cls.id & 0xFFFF, cls.id >> 16
        """The message id's low 16 bits and its high byte, as the header carries them."""
        self.name: str = cls.msgname
        self.extra = bytes((cls.crc_extra,))
        self.format: struct.Struct = cls.unpacker
        """The payload's struct, fields in wire order (pymavlink's ``unpacker``)."""
        self.size: int = cls.unpacker.size


ODOMETRY = Message(mavlink.MAVLink_odometry_message)
VISION_POSITION_ESTIMATE = Message(mavlink.MAVLink_vision_position_estimate_message)
HEARTBEAT = Message(mavlink.MAVLink_heartbeat_message)
DEBUG_VECT = Message(mavlink.MAVLink_debug_vect_message)
DEBUG_FLOAT_ARRAY = Message(mavlink.MAVLink_debug_float_array_message)
NAMED_VALUE_FLOAT = Message(mavlink.MAVLink_named_value_float_message)


def pack_frame(message: Message, payload: bytes, seq: int, system: int, component: int) -> bytes:
    """The unsigned MAVLink 2 frame of ``payload`` (``message.format`` packed) as pymavlink's
    ``_pack`` makes it (``CRC`` must not be None)."""
    body = payload if payload and payload[-1] else payload.rstrip(b"\x00") or payload[:1]
    frame = _HEADER.pack(253, len(body), 0, 0, seq, system, component, message.id_low, message.id_high) + body
    return frame + _CRC16.pack(CRC(message.extra, CRC(frame[1:], 0xFFFF)))  # type: ignore[misc]


def pymavlink_frame(mav: Any, message: Message, payload: bytes) -> bytes:
    """The frame pymavlink itself makes of ``payload`` on ``mav`` (its sequence, ids and signing)."""
    return mavlink.MAVLink_message(message.id, message.name)._pack(mav, message.extra[0], payload)
