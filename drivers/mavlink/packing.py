"""MAVLink 2 frames of one message type packed straight from its field values, as pymavlink packs them.

The daemon sends one SET_POSITION_TARGET_LOCAL_NED per control cycle. Through pymavlink that is a
message object from ``*_encode`` and then ``msg.pack(mav)``: a header object, the payload, the
trailing zeros stripped, the CRC, signing, some twenty Python calls. Between cycles the loop sleeps
and the machine runs other work, so each cycle starts cold, and the cost of a code path is then far
above its cost in a tight loop: measured on the development host, ``msg.pack(mav)`` took about 7 us
in a loop and about 75 us right after a 10 ms sleep, one ``struct`` pack 2 us and 14 us. A
:class:`FramePacker` makes the same bytes with one payload pack, one header pack and one CRC call.

Exactness: the frame is pymavlink's own, signed or not (``tests/test_mavlink_packing.py`` compares
both over random values). The payload ``struct`` is the message class's own; the header, the
stripping of trailing zero bytes (at least one byte stays), the CRC with the message's CRC extra and
the signature (``link_id``, the 48-bit timestamp, the first 6 bytes of SHA-256 of the key and the
frame, then the timestamp one up) follow ``MAVLink_message._pack`` and ``sign_packet``. Only messages
whose fields are all scalar numbers are taken (no arrays, no text): that is every message the daemon
sends on each cycle.
"""

from __future__ import annotations

import hashlib
import struct
from collections.abc import Sequence
from typing import Any, Final

from pymavlink.dialects.v20 import ardupilotmega as mavlink

_HEADER: Final = struct.Struct("<BBBBBBBHB")
_CRC: Final = struct.Struct("<H")
_SIGNATURE_PREFIX: Final = struct.Struct("<BQ")  # link_id and the timestamp; the timestamp's 6 low bytes are kept
_MARKER_V2: Final = 0xFD
_IFLAG_SIGNED: Final = 0x01
_SCALAR_TYPES: Final = frozenset({"float", "double", "int8_t", "uint8_t", "int16_t", "uint16_t", "int32_t",
                                  "uint32_t", "int64_t", "uint64_t"})


class FramePacker:
    """Packs frames of one pymavlink message class from its field values, given in the class's
    ``fieldnames`` order (the order of its ``*_encode`` arguments)."""

    def __init__(self, message_class: Any) -> None:
        names: list[str] = list(message_class.fieldnames)
        if any(message_class.array_lengths) or not set(message_class.fieldtypes) <= _SCALAR_TYPES:
            raise ValueError(f"FramePacker: {message_class.msgname} has array or text fields")
        self.msg_type: str = str(message_class.msgname)
        self.msg_id: int = int(message_class.id)
        self.field_names: tuple[str, ...] = tuple(names)
        #: For each payload field in wire order, its position in ``field_names``.
        self._wire_order: tuple[int, ...] = tuple(names.index(name) for name in message_class.ordered_fieldnames)
        self._payload: struct.Struct = message_class.unpacker
        self._crc_extra = bytes([message_class.crc_extra])
        self._msg_id_low, self._msg_id_high = self.msg_id & 0xFFFF, self.msg_id >> 16

    def pack(self, mav: Any, values: Sequence[Any]) -> bytes:
        """The frame pymavlink's ``msg.pack(mav)`` makes of a message with these field values, at
        ``mav``'s sequence number and ids, signed when ``mav`` signs (its timestamp moves one up, as
        pymavlink's does). A value the field cannot hold raises what pymavlink raises (``struct.error``,
        ``OverflowError``)."""
        if len(values) != len(self.field_names):
            raise ValueError(f"{self.msg_type}: {len(values)} values for {len(self.field_names)} fields")
        payload = self._payload.pack(*[values[i] for i in self._wire_order])
        payload = payload.rstrip(b"\x00") or payload[:1]  # MAVLink 2 drops trailing zeros, keeps one byte
        signing = mav.signing
        signed = bool(signing.sign_outgoing)
        frame = _HEADER.pack(_MARKER_V2, len(payload), _IFLAG_SIGNED if signed else 0, 0, mav.seq, mav.srcSystem,
                             mav.srcComponent, self._msg_id_low, self._msg_id_high) + payload
        frame += _CRC.pack(mavlink.x25crc(frame[1:] + self._crc_extra).crc)
        if signed:
            frame += _SIGNATURE_PREFIX.pack(signing.link_id, signing.timestamp)[:7]
            frame += hashlib.sha256(signing.secret_key + frame).digest()[:6]
            signing.timestamp += 1
        return frame
