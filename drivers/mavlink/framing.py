"""Finding MAVLink frames in bytes, decoded with pymavlink's own ``decode()``.

Why our own framing rather than ``parse_buffer``: with ``robust_parsing = True``
pymavlink's ``parse_buffer`` turns garbage, bad CRCs and bad lengths into
``MAVLink_bad_data`` messages (type ``BAD_DATA``, with a ``reason``) instead of
raising ``MAVError``, but after a frame fails it has consumed the whole length
the frame's header claimed, so a truncated frame swallows the start of the good
frame after it. The framer here decodes the same frames with the same
``decode()`` and, when one fails, resumes the search one byte after its start
marker, so the next good frame is still found. Datagrams never carry half a
frame into the next one.
"""

from __future__ import annotations

import logging
import re
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drivers.mavlink.names import MavMessage

log = logging.getLogger(__name__)

_MARKER_V1 = 0xFE
_MARKER_V2 = 0xFD
_START = re.compile(rb"[\xfd\xfe]")
_HEADER_LEN_V1 = 6
_HEADER_LEN_V2 = 10
_CRC_LEN = 2
_SIGNATURE_LEN = 13
_IFLAG_SIGNED = 0x01


class MavlinkFramer:
    """Finds MAVLink 1 and 2 frames in received bytes and decodes each with pymavlink.

    ``feed(data)`` returns the messages completed by ``data``. For a stream
    (TCP, serial) an incomplete frame waits for more bytes; for a datagram
    (``end_of_datagram=True``) nothing more will come, so an incomplete frame
    is counted as truncated and the search goes on after its start marker.
    A frame with a message id the dialect does not know cannot have its CRC
    checked (pymavlink returns it as ``UNKNOWN_<id>``), so it is counted and the
    search resumes after its start marker, as for a bad CRC: a frame cut short
    whose length runs into the next frame often looks like one.
    """

    def __init__(self, mav: Any) -> None:
        self._mav = mav
        self._buf = bytearray()
        self.garbage_bytes = 0
        self.bad_crc = 0
        self.malformed = 0
        self.truncated = 0
        self.unknown = 0

    def reset(self) -> None:
        """Forget a partial frame (the stream was reconnected)."""
        if self._buf:
            self.truncated += 1
        self._buf.clear()

    def feed(self, data: bytes, *, end_of_datagram: bool = False) -> list[MavMessage]:
        self._buf += data
        buf = self._buf
        size = len(buf)
        pos = 0  # consumed bytes are dropped once at the end: a burst costs linear time
        messages: list[MavMessage] = []
        abandoned = False
        while pos < size:
            start = _START.search(buf, pos)
            if start is None:
                self.garbage_bytes += size - pos
                pos = size
                break
            if start.start() > pos:
                self.garbage_bytes += start.start() - pos
                pos = start.start()
            length = self._frame_length(buf, pos)
            if length == -1:
                # A v2 header with incompatibility flags we do not know.
                self.malformed += 1
                pos += 1
                continue
            if length == 0 or size - pos < length:
                if not end_of_datagram:
                    break
                if abandoned:
                    self.garbage_bytes += 1
                else:
                    self.truncated += 1
                    abandoned = True
                pos += 1
                continue
            message = self._decode(buf[pos:pos + length])
            if message is None:
                pos += 1  # resync: look for the next start marker after this one
                continue
            pos += length
            messages.append(message)
        del buf[:pos]
        return messages

    def _decode(self, frame: bytearray) -> MavMessage | None:
        try:
            message = self._mav.decode(frame)
        except mavlink.MAVError as exc:
            if "CRC" in str(exc.message):
                self.bad_crc += 1
            else:
                self.malformed += 1
            return None
        except Exception:  # a decode bug must not stop the link: count it as malformed
            log.debug("MAVLink frame failed to decode", exc_info=True)
            self.malformed += 1
            return None
        if message.get_type().startswith("UNKNOWN_"):
            # No CRC check is possible without the message's CRC extra, so this may as
            # well be a frame cut short followed by a good one: resync, do not consume.
            self.unknown += 1
            return None
        return message

    @staticmethod
    def _frame_length(buf: bytearray, pos: int) -> int:
        """Total length of the frame at ``pos`` from its header; 0 if the header is
        incomplete, -1 if invalid."""
        available = len(buf) - pos
        if buf[pos] == _MARKER_V2:
            if available < 3:
                return 0
            incompat_flags = buf[pos + 2]
            if incompat_flags & ~_IFLAG_SIGNED:
                return -1
            signature = _SIGNATURE_LEN if incompat_flags & _IFLAG_SIGNED else 0
            return _HEADER_LEN_V2 + buf[pos + 1] + _CRC_LEN + signature
        if available < 2:
            return 0
        return _HEADER_LEN_V1 + buf[pos + 1] + _CRC_LEN
