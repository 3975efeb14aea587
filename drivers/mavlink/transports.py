"""Moving bytes for the link: UDP (udpin/udpout), a reconnecting TCP client, a raw serial port.

A transport calls back into its :class:`~drivers.mavlink.link.MavlinkLink` with what it
receives (``_on_datagram``, ``_on_stream_data``) and counts into the link's counters.
"""

from __future__ import annotations

import asyncio
import logging
import os
import socket
import termios
import time
from collections.abc import Iterable
from typing import TYPE_CHECKING, Any

from drivers.interfaces import DriverInitError
from drivers.mavlink.endpoints import BAUD_RATES, Endpoint

if TYPE_CHECKING:
    from drivers.mavlink.link import MavlinkLink

log = logging.getLogger(__name__)

#: A transmit buffer beyond this many bytes means the other end does not keep up:
#: further messages are dropped (and counted) rather than queued without bound.
DEFAULT_MAX_TX_BUFFER_BYTES = 64 * 1024


class Counters:
    """Named monotonic counters; ``snapshot()`` for the log."""

    def __init__(self, names: Iterable[str]) -> None:
        self._values = dict.fromkeys(names, 0)

    def add(self, name: str, amount: int = 1) -> None:
        self._values[name] = self._values.get(name, 0) + amount

    def snapshot(self) -> dict[str, int]:
        return dict(self._values)


class Transport:
    """One way of moving bytes; calls back into the link with what it receives."""

    def __init__(self, link: MavlinkLink, endpoint: Endpoint, max_tx_buffer_bytes: int) -> None:
        self._link = link
        self._endpoint = endpoint
        self._max_tx_buffer_bytes = max_tx_buffer_bytes
        self._closing = False
        #: Monotonic time the connection went down and has not come back (TCP, serial), else None.
        self.down_since_s: float | None = None
        self.down_why = ""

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

    def set_peer(self, address: Any) -> None:
        """Reply to ``address`` from now on (``udpin`` only: the link decides whom to bind to)."""


class _DatagramProtocol(asyncio.DatagramProtocol):
    def __init__(self, owner: UdpTransport) -> None:
        self._owner = owner

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        self._owner.on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        self._owner.on_error(exc)


class UdpTransport(Transport):
    def __init__(self, link: MavlinkLink, endpoint: Endpoint, max_tx_buffer_bytes: int) -> None:
        super().__init__(link, endpoint, max_tx_buffer_bytes)
        self._listen = endpoint.kind == "udpin"
        self._transport: asyncio.DatagramTransport | None = None
        self._peer: Any = None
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

    def set_peer(self, address: Any) -> None:
        if self._listen:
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
    def __init__(self, owner: TcpTransport) -> None:
        self._owner = owner
        self.lost = asyncio.Event()

    def data_received(self, data: bytes) -> None:
        self._owner.on_data(data)

    def connection_lost(self, exc: Exception | None) -> None:
        self.lost.set()


class TcpTransport(Transport):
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
        self.down_since_s = None
        self._failures_logged = 0
        log.info("MAVLink %s: connected", self._endpoint)

    async def open(self) -> None:
        try:
            await self._connect()
        except socket.gaierror as exc:
            raise DriverInitError(f"MAVLink {self._endpoint}: cannot resolve host: {exc}") from exc
        except (OSError, TimeoutError) as exc:
            self.down_since_s, self.down_why = time.monotonic(), f"cannot connect: {exc}"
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
            self.down_since_s, self.down_why = time.monotonic(), "connection lost"
            log.warning("MAVLink %s: connection lost; reconnecting", self._endpoint)
            await asyncio.sleep(self.INITIAL_BACKOFF_S)
        await self._closed.wait()

    def close(self) -> None:
        self._closing = True
        if self._transport is not None:
            self._transport.close()
        self._closed.set()


class SerialTransport(Transport):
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
            _set_raw(fd, BAUD_RATES[self._endpoint.baud])
        except (termios.error, OSError) as exc:
            os.close(fd)
            raise DriverInitError(f"MAVLink {self._endpoint}: {device} is not a usable tty: {exc}") from exc
        self._fd = fd
        self._pending.clear()
        self._link._framer.reset()
        self._loop.add_reader(fd, self._on_readable)
        self.down_since_s = None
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
        self.down_since_s, self.down_why = time.monotonic(), why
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
