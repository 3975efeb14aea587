"""MAVLink on asyncio transports: endpoints, the pymavlink codec, our heartbeat, routing.

Endpoints are written as pymavlink writes them:

- ``udpin:HOST:PORT``: listen; replies go to the address the target system
  was last heard from (before it is heard: to whoever sent last);
- ``udpout:HOST:PORT``: send there, and hear replies on the same socket;
- ``tcp:HOST:PORT``: a TCP client that reconnects with backoff when the link drops;
- ``DEVICE:BAUD``: a serial port (``/dev/ttyACM0:115200``), raw mode, non-blocking.

pymavlink is used as the codec only: messages are built with the
``ardupilotmega`` dialect's ``*_encode`` methods and ``pack()``, and every
frame found in the byte stream is decoded with ``MAVLink.decode()``. No
``mavutil`` blocking read runs anywhere.

Why our own framing rather than ``parse_buffer``: with ``robust_parsing = True``
pymavlink's ``parse_buffer`` turns garbage, bad CRCs and bad lengths into
``MAVLink_bad_data`` messages (type ``BAD_DATA``, with a ``reason``) instead of
raising ``MAVError``, but after a frame fails it has consumed the whole length
the frame's header claimed, so a truncated frame swallows the start of the good
frame after it. The framer here decodes the same frames with the same
``decode()`` and, when one fails, resumes the search one byte after its start
marker, so the next good frame is still found. Datagrams never carry half a
frame into the next one.

Everything received is counted; nothing malformed raises. Messages from
systems or components other than the target, and messages addressed to
someone else, are counted and never reach a subscriber.
"""

from __future__ import annotations

import asyncio
import logging
import math
import os
import re
import socket
import termios
import time
from collections import deque
from collections.abc import Awaitable, Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Literal, Self

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drivers.interfaces import DriverInitError, DriverTimeoutError, Link, RawTap

log = logging.getLogger(__name__)

#: A decoded pymavlink message (``MAVLink_message``); typed loosely because
#: pymavlink's generated classes are not typed for mypy.
MavMessage = Any
#: ``callback(message, receive_monotonic_s)``; called on the event loop, must not block.
MessageCallback = Callable[[MavMessage, float], None]

TOPIC_RX = "/mavlink/rx"
TOPIC_TX = "/mavlink/tx"

_MARKER_V1 = 0xFE
_MARKER_V2 = 0xFD
_START = re.compile(rb"[\xfd\xfe]")
_HEADER_LEN_V1 = 6
_HEADER_LEN_V2 = 10
_CRC_LEN = 2
_SIGNATURE_LEN = 13
_IFLAG_SIGNED = 0x01

#: A transmit buffer beyond this many bytes means the other end does not keep up:
#: further messages are dropped (and counted) rather than queued without bound.
DEFAULT_MAX_TX_BUFFER_BYTES = 64 * 1024

_BAUD_RATES: dict[int, int] = {
    int(name[1:]): getattr(termios, name)
    for name in dir(termios)
    if re.fullmatch(r"B\d+", name) and int(name[1:]) > 0
}


# --- Endpoints -----------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class Endpoint:
    """A parsed endpoint string; ``host``/``port`` for sockets, ``device``/``baud`` for serial."""

    kind: Literal["udpin", "udpout", "tcp", "serial"]
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"{self.device}:{self.baud}"
        return f"{self.kind}:{self.host}:{self.port}"


_HOST_PORT = re.compile(r"^(?P<host>[^:\s]+):(?P<port>\d{1,5})$")
_FORMS = "udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT or DEVICE:BAUD"


def parse_endpoint(text: str) -> Endpoint:
    """Parse an endpoint string; raise ``ValueError`` naming what is wrong with it."""
    for kind in ("udpin", "udpout", "tcp"):
        prefix = kind + ":"
        if text.startswith(prefix):
            match = _HOST_PORT.match(text[len(prefix):])
            if match is None:
                raise ValueError(f"MAVLink endpoint {text!r}: expected {kind}:HOST:PORT")
            port = int(match["port"])
            lowest = 0 if kind == "udpin" else 1
            if not lowest <= port <= 65535:
                raise ValueError(f"MAVLink endpoint {text!r}: port {port} outside {lowest}..65535")
            return Endpoint(kind=kind, host=match["host"], port=port)
    if text.split(":", 1)[0] in ("udp", "tcpin", "udpbcast", "serial"):
        raise ValueError(f"MAVLink endpoint {text!r}: not supported here; use one of {_FORMS}")
    device, sep, baud_text = text.rpartition(":")
    if not sep or not device or not baud_text.isdigit():
        raise ValueError(f"MAVLink endpoint {text!r}: expected one of {_FORMS}")
    baud = int(baud_text)
    if baud not in _BAUD_RATES:
        raise ValueError(
            f"MAVLink endpoint {text!r}: baud rate {baud} not supported by termios "
            f"(e.g. 57600, 115200, 921600)")
    return Endpoint(kind="serial", device=device, baud=baud)


# --- Framing -------------------------------------------------------------------------------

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


# --- Transports ----------------------------------------------------------------------------

class _Counters:
    """Named monotonic counters; ``snapshot()`` for the log."""

    def __init__(self, names: Iterable[str]) -> None:
        self._values = dict.fromkeys(names, 0)

    def add(self, name: str, amount: int = 1) -> None:
        self._values[name] = self._values.get(name, 0) + amount

    def snapshot(self) -> dict[str, int]:
        return dict(self._values)


class _Transport:
    """One way of moving bytes; calls back into the link with what it receives."""

    def __init__(self, link: MavlinkLink, endpoint: Endpoint, max_tx_buffer_bytes: int) -> None:
        self._link = link
        self._endpoint = endpoint
        self._max_tx_buffer_bytes = max_tx_buffer_bytes
        self._closing = False

    async def open(self) -> None:
        raise NotImplementedError

    def write(self, data: bytes) -> bool:
        """Queue ``data``; False when it cannot be taken (not connected, buffer full)."""
        raise NotImplementedError

    async def run(self) -> None:
        """Keep the transport alive (reconnect) until closed or cancelled."""
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def local_address(self) -> tuple[str, int] | None:
        return None

    def note_sender(self, address: Any, from_target: bool) -> None:
        """A datagram from ``address`` was decoded (UDP only)."""


class _DatagramProtocol(asyncio.DatagramProtocol):
    def __init__(self, owner: _UdpTransport) -> None:
        self._owner = owner

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        self._owner.on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        self._owner.on_error(exc)


class _UdpTransport(_Transport):
    def __init__(self, link: MavlinkLink, endpoint: Endpoint, max_tx_buffer_bytes: int) -> None:
        super().__init__(link, endpoint, max_tx_buffer_bytes)
        self._listen = endpoint.kind == "udpin"
        self._transport: asyncio.DatagramTransport | None = None
        self._peer: Any = None
        self._peer_is_target = False
        self._closed = asyncio.Event()

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        address = (self._endpoint.host, self._endpoint.port)
        try:
            if self._listen:
                transport, _ = await loop.create_datagram_endpoint(
                    lambda: _DatagramProtocol(self), local_addr=address)
            else:
                transport, _ = await loop.create_datagram_endpoint(
                    lambda: _DatagramProtocol(self), remote_addr=address)
        except OSError as exc:
            raise DriverInitError(f"MAVLink {self._endpoint}: cannot open the UDP socket: {exc}") from exc
        self._transport = transport

    def on_datagram(self, data: bytes, addr: Any) -> None:
        self._link._on_datagram(data, addr)

    def on_error(self, exc: Exception) -> None:
        # A udpout peer that is not listening yet answers with ICMP port unreachable.
        self._link._counters.add("udp_errors")
        log.debug("MAVLink %s: socket error %s", self._endpoint, exc)

    def note_sender(self, address: Any, from_target: bool) -> None:
        if not self._listen:
            return
        if from_target:
            if address != self._peer:
                log.info("MAVLink %s: replying to %s (the target system)", self._endpoint, address)
            self._peer = address
            self._peer_is_target = True
        elif not self._peer_is_target:
            self._peer = address

    def write(self, data: bytes) -> bool:
        transport = self._transport
        if transport is None or transport.is_closing():
            return False
        # The selector datagram transport buffers what the socket cannot take yet.
        buffered = transport.get_write_buffer_size()  # type: ignore[attr-defined]
        if buffered > self._max_tx_buffer_bytes:
            return False
        if self._listen:
            if self._peer is None:
                self._link._counters.add("tx_no_peer")
                return False
            transport.sendto(data, self._peer)
        else:
            transport.sendto(data)
        return True

    async def run(self) -> None:
        await self._closed.wait()

    def close(self) -> None:
        self._closing = True
        if self._transport is not None:
            self._transport.close()
        self._closed.set()

    def local_address(self) -> tuple[str, int] | None:
        if self._transport is None:
            return None
        sockname = self._transport.get_extra_info("sockname")
        return (str(sockname[0]), int(sockname[1])) if sockname else None


class _StreamProtocol(asyncio.Protocol):
    def __init__(self, owner: _TcpTransport) -> None:
        self._owner = owner
        self.lost = asyncio.Event()

    def data_received(self, data: bytes) -> None:
        self._owner.on_data(data)

    def connection_lost(self, exc: Exception | None) -> None:
        self.lost.set()


class _TcpTransport(_Transport):
    """A TCP client that reconnects with exponential backoff."""

    INITIAL_BACKOFF_S = 0.2
    MAX_BACKOFF_S = 5.0
    CONNECT_TIMEOUT_S = 3.0

    def __init__(self, link: MavlinkLink, endpoint: Endpoint, max_tx_buffer_bytes: int) -> None:
        super().__init__(link, endpoint, max_tx_buffer_bytes)
        self._transport: asyncio.Transport | None = None
        self._protocol: _StreamProtocol | None = None
        self._closed = asyncio.Event()
        self._failures_logged = 0

    async def _connect(self) -> None:
        loop = asyncio.get_running_loop()
        transport, protocol = await asyncio.wait_for(
            loop.create_connection(lambda: _StreamProtocol(self), self._endpoint.host, self._endpoint.port),
            self.CONNECT_TIMEOUT_S)
        self._link._framer.reset()
        self._transport, self._protocol = transport, protocol
        self._link._counters.add("tcp_connects")
        self._failures_logged = 0
        log.info("MAVLink %s: connected", self._endpoint)

    async def open(self) -> None:
        try:
            await self._connect()
        except socket.gaierror as exc:
            raise DriverInitError(f"MAVLink {self._endpoint}: cannot resolve host: {exc}") from exc
        except (OSError, TimeoutError) as exc:
            log.warning("MAVLink %s: cannot connect yet (%s); retrying in the background", self._endpoint, exc)

    def on_data(self, data: bytes) -> None:
        self._link._on_stream_data(data)

    def write(self, data: bytes) -> bool:
        transport = self._transport
        if transport is None or transport.is_closing():
            return False
        if transport.get_write_buffer_size() > self._max_tx_buffer_bytes:
            return False
        transport.write(data)
        return True

    async def run(self) -> None:
        backoff_s = self.INITIAL_BACKOFF_S
        while not self._closing:
            if self._protocol is None:
                try:
                    await self._connect()
                except (OSError, TimeoutError) as exc:
                    self._link._counters.add("tcp_connect_failures")
                    level = logging.WARNING if self._failures_logged < 3 else logging.DEBUG
                    self._failures_logged += 1
                    log.log(level, "MAVLink %s: connect failed (%s); retrying in %.1f s",
                            self._endpoint, exc, backoff_s)
                    await asyncio.sleep(backoff_s)
                    backoff_s = min(2.0 * backoff_s, self.MAX_BACKOFF_S)
                    continue
                backoff_s = self.INITIAL_BACKOFF_S
            assert self._protocol is not None
            await self._protocol.lost.wait()
            self._transport, self._protocol = None, None
            if self._closing:
                break
            self._link._counters.add("tcp_disconnects")
            log.warning("MAVLink %s: connection lost; reconnecting", self._endpoint)
            await asyncio.sleep(self.INITIAL_BACKOFF_S)
        await self._closed.wait()

    def close(self) -> None:
        self._closing = True
        if self._transport is not None:
            self._transport.close()
        self._closed.set()


class _SerialTransport(_Transport):
    """A tty in raw mode, non-blocking, driven by the loop's reader and writer callbacks."""

    INITIAL_BACKOFF_S = 0.5
    MAX_BACKOFF_S = 5.0

    def __init__(self, link: MavlinkLink, endpoint: Endpoint, max_tx_buffer_bytes: int) -> None:
        super().__init__(link, endpoint, max_tx_buffer_bytes)
        self._fd: int | None = None
        self._pending = bytearray()
        self._failed = asyncio.Event()
        self._closed = asyncio.Event()
        self._loop: asyncio.AbstractEventLoop | None = None

    async def open(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._open_fd()

    def _open_fd(self) -> None:
        assert self._loop is not None
        device = self._endpoint.device
        try:
            fd = os.open(device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as exc:
            raise DriverInitError(f"MAVLink {self._endpoint}: cannot open {device}: {exc}") from exc
        try:
            _set_raw(fd, _BAUD_RATES[self._endpoint.baud])
        except (termios.error, OSError) as exc:
            os.close(fd)
            raise DriverInitError(f"MAVLink {self._endpoint}: {device} is not a usable tty: {exc}") from exc
        self._fd = fd
        self._pending.clear()
        self._link._framer.reset()
        self._loop.add_reader(fd, self._on_readable)
        log.info("MAVLink %s: serial port open", self._endpoint)

    def _on_readable(self) -> None:
        fd = self._fd
        if fd is None:
            return
        try:
            data = os.read(fd, 4096)
        except BlockingIOError:
            return
        except OSError as exc:
            self._fail(f"read failed: {exc}")
            return
        if not data:
            self._fail("end of file")
            return
        self._link._on_stream_data(data)

    def _on_writable(self) -> None:
        self._flush()

    def _flush(self) -> None:
        fd = self._fd
        if fd is None:
            return
        try:
            written = os.write(fd, self._pending)
        except BlockingIOError:
            written = 0
        except OSError as exc:
            self._fail(f"write failed: {exc}")
            return
        del self._pending[:written]
        assert self._loop is not None
        if self._pending:
            self._loop.add_writer(fd, self._on_writable)
        else:
            self._loop.remove_writer(fd)

    def write(self, data: bytes) -> bool:
        if self._fd is None:
            return False
        if len(self._pending) + len(data) > self._max_tx_buffer_bytes:
            return False
        self._pending += data
        self._flush()
        return True

    def _fail(self, why: str) -> None:
        if self._fd is None:
            return
        log.warning("MAVLink %s: %s; reopening", self._endpoint, why)
        self._link._counters.add("serial_errors")
        self._release_fd()
        self._failed.set()

    def _release_fd(self) -> None:
        fd, self._fd = self._fd, None
        if fd is None or self._loop is None:
            return
        self._loop.remove_reader(fd)
        self._loop.remove_writer(fd)
        os.close(fd)

    async def run(self) -> None:
        backoff_s = self.INITIAL_BACKOFF_S
        while not self._closing:
            if self._fd is None:
                try:
                    self._open_fd()
                    backoff_s = self.INITIAL_BACKOFF_S
                except DriverInitError as exc:
                    log.debug("%s; retrying in %.1f s", exc, backoff_s)
                    await asyncio.sleep(backoff_s)
                    backoff_s = min(2.0 * backoff_s, self.MAX_BACKOFF_S)
                    continue
            self._failed.clear()
            await self._failed.wait()
        await self._closed.wait()

    def close(self) -> None:
        self._closing = True
        self._release_fd()
        self._failed.set()
        self._closed.set()


def _set_raw(fd: int, speed: int) -> None:
    """Raw 8N1 at ``speed`` (a termios ``B*`` constant), no flow control, as ``cfmakeraw`` does."""
    iflag, oflag, cflag, lflag, _, _, cc = termios.tcgetattr(fd)
    iflag &= ~(termios.IGNBRK | termios.BRKINT | termios.PARMRK | termios.ISTRIP | termios.INLCR
               | termios.IGNCR | termios.ICRNL | termios.IXON | termios.IXOFF | termios.IXANY)
    oflag &= ~termios.OPOST
    lflag &= ~(termios.ECHO | termios.ECHONL | termios.ICANON | termios.ISIG | termios.IEXTEN)
    cflag &= ~(termios.CSIZE | termios.PARENB | termios.CSTOPB | termios.CRTSCTS)
    cflag |= termios.CS8 | termios.CREAD | termios.CLOCAL
    cc[termios.VMIN] = 0
    cc[termios.VTIME] = 0
    termios.tcsetattr(fd, termios.TCSANOW, [iflag, oflag, cflag, lflag, speed, speed, cc])


# --- The link ------------------------------------------------------------------------------

class MessageQueue:
    """Messages of some types as they arrive, for a protocol exchange (``with`` closes it).

    Holds at most ``maxsize`` messages; when full the oldest is dropped.
    """

    def __init__(self, link: MavlinkLink, msg_types: Iterable[str], maxsize: int = 256) -> None:
        self._items: deque[tuple[MavMessage, float]] = deque(maxlen=maxsize)
        self._arrived = asyncio.Event()
        self._unsubscribers = [link.subscribe(msg_type, self._put) for msg_type in msg_types]

    def _put(self, msg: MavMessage, t: float) -> None:
        self._items.append((msg, t))
        self._arrived.set()

    async def get(self, timeout_s: float) -> tuple[MavMessage, float]:
        """The oldest queued message and its receive time; raise ``TimeoutError`` if none comes."""
        async with asyncio.timeout(timeout_s):
            while not self._items:
                self._arrived.clear()
                await self._arrived.wait()
        return self._items.popleft()

    def close(self) -> None:
        for unsubscribe in self._unsubscribers:
            unsubscribe()
        self._unsubscribers = []

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


_COUNTER_NAMES = (
    "rx_bytes", "rx_messages", "rx_garbage_bytes", "rx_bad_crc", "rx_malformed", "rx_truncated",
    "rx_unknown_msgid", "rx_other_system", "rx_other_component", "rx_not_for_us",
    "tx_messages", "tx_dropped", "tx_encode_errors", "tx_no_peer",
    "callback_errors", "tap_errors", "service_errors", "udp_errors",
    "tcp_connects", "tcp_disconnects", "tcp_connect_failures", "serial_errors",
)


class MavlinkLink(Link):
    """One MAVLink connection to one vehicle (``target_system``/``target_component``).

    ``async with link:`` opens the endpoint; ``await link.run()`` sends our
    HEARTBEAT every ``heartbeat_period_s`` as an onboard controller, keeps the
    transport alive, and runs the services the roles registered with
    :meth:`add_service`. ``target_component`` 0 accepts every component of
    the target system.
    """

    name = "mavlink"

    def __init__(
        self,
        endpoint: str,
        source_system: int,
        source_component: int,
        target_system: int,
        target_component: int,
        tap: RawTap | None = None,
        heartbeat_period_s: float = 1.0,
        *,
        max_tx_buffer_bytes: int = DEFAULT_MAX_TX_BUFFER_BYTES,
    ) -> None:
        for what, value, lowest in (("source_system", source_system, 1),
                                    ("source_component", source_component, 1),
                                    ("target_system", target_system, 1),
                                    ("target_component", target_component, 0)):
            if not lowest <= value <= 255:
                raise ValueError(f"MavlinkLink: {what} must be in {lowest}..255, got {value!r}")
        if not heartbeat_period_s > 0.0:
            raise ValueError(f"MavlinkLink: heartbeat_period_s must be > 0, got {heartbeat_period_s!r}")
        self.endpoint = parse_endpoint(endpoint)
        self.source_system = source_system
        self.source_component = source_component
        self.target_system = target_system
        self.target_component = target_component
        self._tap = tap
        self._heartbeat_period_s = heartbeat_period_s
        self._max_tx_buffer_bytes = max_tx_buffer_bytes
        self._mav = mavlink.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self._mav.robust_parsing = True
        self._framer = MavlinkFramer(self._mav)
        self._counters = _Counters(_COUNTER_NAMES)
        self._subscribers: dict[str, list[MessageCallback]] = {}
        self._services: list[tuple[str, Callable[[], Awaitable[None]]]] = []
        self._service_tasks: list[asyncio.Task[None]] = []
        self._task_group: asyncio.TaskGroup | None = None
        self._transport: _Transport | None = None
        self._command_locks: dict[int, asyncio.Lock] = {}
        self._foreign_seen: set[tuple[int, int]] = set()
        self._callback_errors_logged: set[str] = set()
        self._created_monotonic_s = time.monotonic()
        self._closed = asyncio.Event()
        self._is_closed = False

    # -- Lifecycle

    async def open(self) -> None:
        if self._is_closed:
            raise DriverInitError(f"MAVLink {self.endpoint}: the link was closed; make a new one")
        if self._transport is not None:
            return
        transport: _Transport
        if self.endpoint.kind in ("udpin", "udpout"):
            transport = _UdpTransport(self, self.endpoint, self._max_tx_buffer_bytes)
        elif self.endpoint.kind == "tcp":
            transport = _TcpTransport(self, self.endpoint, self._max_tx_buffer_bytes)
        else:
            transport = _SerialTransport(self, self.endpoint, self._max_tx_buffer_bytes)
        await transport.open()
        self._transport = transport
        log.info("MAVLink %s open: we are %d/%d, following system %d component %s",
                 self.endpoint, self.source_system, self.source_component, self.target_system,
                 self.target_component or "any")

    async def close(self) -> None:
        if self._is_closed:
            return
        self._is_closed = True
        if self._transport is not None:
            self._transport.close()
        self._closed.set()
        log.info("MAVLink %s closed: %s", self.endpoint, self.counters())

    async def run(self) -> None:
        if self._transport is None:
            raise DriverInitError(f"MAVLink {self.endpoint}: run() before open()")
        async with asyncio.TaskGroup() as group:
            self._task_group = group
            own = [group.create_task(self._transport.run(), name=f"mavlink-transport {self.endpoint}"),
                   group.create_task(self._heartbeat_loop(), name="mavlink-heartbeat")]
            for name, factory in self._services:
                self._start_service(name, factory)
            try:
                await self._closed.wait()
            finally:
                self._task_group = None
                for task in own + self._service_tasks:
                    task.cancel()

    def add_service(self, name: str, factory: Callable[[], Awaitable[None]]) -> None:
        """Run ``await factory()`` inside :meth:`run` (restarted a second after an error)."""
        self._services.append((name, factory))
        if self._task_group is not None:
            self._start_service(name, factory)

    def _start_service(self, name: str, factory: Callable[[], Awaitable[None]]) -> None:
        assert self._task_group is not None
        self._service_tasks.append(self._task_group.create_task(self._run_service(name, factory), name=name))

    async def _run_service(self, name: str, factory: Callable[[], Awaitable[None]]) -> None:
        while True:
            try:
                await factory()
                return
            except Exception:
                self._counters.add("service_errors")
                log.exception("MAVLink service %s failed; restarting it in 1 s", name)
                await asyncio.sleep(1.0)

    async def _heartbeat_loop(self) -> None:
        loop = asyncio.get_running_loop()
        deadline = loop.time()
        while True:
            self.send(self._mav.heartbeat_encode(
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                mavlink.MAV_STATE_ACTIVE))
            deadline += self._heartbeat_period_s
            delay = deadline - loop.time()
            if delay < 0.0:  # the loop was blocked: start the schedule again from now
                deadline = loop.time()
                delay = 0.0
            await asyncio.sleep(delay)

    # -- What the roles use

    @property
    def mav(self) -> Any:
        """The pymavlink encoder (``link.mav.command_long_encode(...)``); do not call its ``send``."""
        return self._mav

    def local_address(self) -> tuple[str, int] | None:
        """The bound UDP address (for ``udpin`` on port 0), else None."""
        return self._transport.local_address() if self._transport is not None else None

    def time_boot_ms(self) -> int:
        """Our own ``time_boot_ms`` for outgoing messages: ms since this link was made."""
        return int((time.monotonic() - self._created_monotonic_s) * 1000.0) & 0xFFFFFFFF

    def subscribe(self, msg_type: str, callback: MessageCallback) -> Callable[[], None]:
        """Call ``callback(msg, receive_monotonic_s)`` for each ``msg_type`` message from the
        target; returns the function that unsubscribes."""
        callbacks = self._subscribers.setdefault(msg_type, [])
        callbacks.append(callback)

        def unsubscribe() -> None:
            if callback in callbacks:
                callbacks.remove(callback)

        return unsubscribe

    def queue(self, *msg_types: str, maxsize: int = 256) -> MessageQueue:
        """A :class:`MessageQueue` of these types from the target (use it in ``with``)."""
        return MessageQueue(self, msg_types, maxsize)

    def send(self, msg: MavMessage) -> bool:
        """Encode and queue ``msg``; never blocks. False (and counted) when it was dropped."""
        if self._transport is None or self._is_closed:
            self._counters.add("tx_dropped")
            return False
        try:
            data = msg.pack(self._mav)
        except Exception as exc:  # struct.error for a field out of range, TypeError for a wrong type
            self._counters.add("tx_encode_errors")
            log.warning("MAVLink: cannot encode %s: %s", msg.get_type(), exc)
            return False
        self._mav.seq = (self._mav.seq + 1) % 256
        if not self._transport.write(data):
            self._counters.add("tx_dropped")
            return False
        self._counters.add("tx_messages")
        if self._tap is not None:
            self._emit_tap(TOPIC_TX, msg, time.monotonic(), self.source_system, self.source_component)
        return True

    async def command_long(
        self,
        command: int,
        params: Sequence[float] = (),
        *,
        timeout_s: float = 1.0,
        retries: int = 3,
    ) -> int:
        """Send COMMAND_LONG ``command`` with up to seven ``params``; return the MAV_RESULT of
        its COMMAND_ACK.

        Resends (with ``confirmation`` counting up) each time ``timeout_s`` passes
        without an ack, ``retries`` times; an ack of MAV_RESULT_IN_PROGRESS keeps
        waiting without resending. Raises :class:`DriverTimeoutError` if no final
        ack comes. One command of each id is in flight at a time.
        """
        if len(params) > 7:
            raise ValueError(f"command_long: at most 7 params, got {len(params)}")
        values = [float(p) for p in params] + [0.0] * (7 - len(params))
        name = command_name(command)
        lock = self._command_locks.setdefault(command, asyncio.Lock())
        async with lock:
            with self.queue("COMMAND_ACK") as acks:
                for attempt in range(retries + 1):
                    self.send(self._mav.command_long_encode(
                        self.target_system, self.target_component or 0, command, min(attempt, 255), *values))
                    deadline = asyncio.get_running_loop().time() + timeout_s
                    while True:
                        remaining = deadline - asyncio.get_running_loop().time()
                        if remaining <= 0.0:
                            break
                        try:
                            ack, _ = await acks.get(remaining)
                        except TimeoutError:
                            break
                        if ack.command != command:
                            continue
                        if ack.result == mavlink.MAV_RESULT_IN_PROGRESS:
                            deadline = asyncio.get_running_loop().time() + timeout_s
                            continue
                        return int(ack.result)
                    log.debug("MAVLink: no COMMAND_ACK for %s (try %d of %d)", name, attempt + 1, retries + 1)
        raise DriverTimeoutError(
            f"MAVLink {self.endpoint}: no COMMAND_ACK for {name} from system {self.target_system} "
            f"after {retries + 1} tries of {timeout_s:g} s")

    def counters(self) -> Mapping[str, int]:
        values = self._counters.snapshot()
        values["rx_garbage_bytes"] = self._framer.garbage_bytes
        values["rx_bad_crc"] = self._framer.bad_crc
        values["rx_malformed"] = self._framer.malformed
        values["rx_truncated"] = self._framer.truncated
        values["rx_unknown_msgid"] = self._framer.unknown
        return values

    # -- Receiving (called by the transports)

    def _on_datagram(self, data: bytes, address: Any) -> None:
        now = time.monotonic()
        self._counters.add("rx_bytes", len(data))
        messages = self._framer.feed(data, end_of_datagram=True)
        from_target = any(m.get_srcSystem() == self.target_system for m in messages)
        if messages and self._transport is not None:
            self._transport.note_sender(address, from_target)
        for msg in messages:
            self._dispatch(msg, now)

    def _on_stream_data(self, data: bytes) -> None:
        now = time.monotonic()
        self._counters.add("rx_bytes", len(data))
        for msg in self._framer.feed(data):
            self._dispatch(msg, now)

    def _dispatch(self, msg: MavMessage, now: float) -> None:
        msg_type: str = msg.get_type()
        self._counters.add("rx_messages")
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        if self._tap is not None:
            self._emit_tap(TOPIC_RX, msg, now, sysid, compid)
        if sysid != self.target_system:
            self._counters.add("rx_other_system")
            self._note_foreign(sysid, compid, msg_type)
            return
        if self.target_component and compid != self.target_component:
            self._counters.add("rx_other_component")
            self._note_foreign(sysid, compid, msg_type)
            return
        if not self._addressed_to_us(msg):
            self._counters.add("rx_not_for_us")
            return
        for callback in tuple(self._subscribers.get(msg_type, ())):
            try:
                callback(msg, now)
            except Exception:
                self._counters.add("callback_errors")
                if msg_type not in self._callback_errors_logged:
                    self._callback_errors_logged.add(msg_type)
                    log.exception("MAVLink: a %s subscriber failed (logged once; counted after)", msg_type)

    def _addressed_to_us(self, msg: MavMessage) -> bool:
        target_system = getattr(msg, "target_system", 0)
        if target_system not in (0, self.source_system):
            return False
        target_component = getattr(msg, "target_component", 0)
        return bool(target_component in (0, self.source_component))

    def _note_foreign(self, sysid: int, compid: int, msg_type: str) -> None:
        if (sysid, compid) in self._foreign_seen:
            return
        self._foreign_seen.add((sysid, compid))
        log.info("MAVLink %s: ignoring system %d component %d (first seen: %s); we follow system %d "
                 "component %s", self.endpoint, sysid, compid, msg_type, self.target_system,
                 self.target_component or "any")

    def _emit_tap(self, topic: str, msg: MavMessage, t: float, sysid: int, compid: int) -> None:
        assert self._tap is not None
        try:
            fields = msg.to_dict()
            fields.pop("mavpackettype", None)
            record = {
                "t_monotonic_s": t,
                "msg_type": msg.get_type(),
                "msg_id": msg.get_msgId(),
                "sysid": sysid,
                "compid": compid,
                "seq": msg.get_seq(),
                "fields": _json_safe(fields),
            }
            self._tap(topic, record)
        except Exception:
            self._counters.add("tap_errors")
            log.debug("MAVLink tap failed", exc_info=True)


def _json_safe(value: Any) -> Any:
    """Replace NaN and infinities (not JSON) by None, recursively."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    if isinstance(value, bytes):
        return value.hex()
    return value


def command_name(command: int) -> str:
    """``MAV_CMD_...`` for a command id, or the number."""
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else f"MAV_CMD {command}"


def result_name(result: int) -> str:
    """``MAV_RESULT_...`` for a result code, or the number."""
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"MAV_RESULT {result}"
