"""The simulated vehicle's side of a MAVLink endpoint: ``udpin``, ``udpout`` or ``tcpin``.

Endpoint strings are parsed by the daemon's own :func:`~drivers.mavlink.endpoints.parse_vehicle_endpoint`
and frames are found by the daemon's own :class:`~drivers.mavlink.framing.MavlinkFramer` (one per TCP
client, one for all datagrams), decoding with the vehicle's pymavlink object, so that signing is checked
exactly as the vehicle's MAVLink state says. What differs from the daemon's transports is the role: here
``udpin`` answers the last sender and ``tcpin`` is a server for any number of clients (as SITL's
``--serialN tcp:N`` is).
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from typing import Any

from drivers.mavlink.endpoints import parse_vehicle_endpoint
from drivers.mavlink.framing import MavlinkFramer

log = logging.getLogger(__name__)

#: ``on_message(message, peer)``: ``peer`` is the UDP address or the TCP client's key.
MessageSink = Callable[[Any, Any], None]


class _DatagramFace(asyncio.DatagramProtocol):
    def __init__(self, owner: VehicleEndpoint) -> None:
        self._owner = owner

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self._owner.on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        log.debug("simulated vehicle: UDP error %s", exc)


class _StreamFace(asyncio.Protocol):
    def __init__(self, owner: VehicleEndpoint) -> None:
        self._owner = owner
        self.transport: asyncio.Transport | None = None
        self.framer = MavlinkFramer(owner.mav)

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        self._owner.clients.add(self)
        log.info("simulated vehicle: TCP client %s connected", transport.get_extra_info("peername"))

    def data_received(self, data: bytes) -> None:
        self._owner.deliver(self.framer, self.framer.feed(data), id(self))

    def connection_lost(self, exc: Exception | None) -> None:
        self._owner.clients.discard(self)
        self._owner.forget(self.framer)


class VehicleEndpoint:
    """udpin / udpout / tcpin for the vehicle; ``on_message`` gets every decoded frame."""

    def __init__(self, text: str, mav: Any, on_message: MessageSink) -> None:
        endpoint = parse_vehicle_endpoint(text)
        self.kind = endpoint.kind
        self.address = (endpoint.host, endpoint.port)
        self.mav = mav
        self.on_message = on_message
        self.clients: set[_StreamFace] = set()
        #: Deaf (a lost link): bytes are dropped before framing.
        self.deaf = False
        self._udp: asyncio.DatagramTransport | None = None
        self._server: asyncio.Server | None = None
        self._peer: Any = None
        self._datagram_framer = MavlinkFramer(mav)
        self._rx_bad_gone = 0  # counted by framers of TCP clients that have gone

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            if self.kind == "udpin":
                self._udp, _ = await loop.create_datagram_endpoint(lambda: _DatagramFace(self),
                                                                   local_addr=self.address)
            elif self.kind == "udpout":
                self._udp, _ = await loop.create_datagram_endpoint(lambda: _DatagramFace(self),
                                                                   remote_addr=self.address)
            else:
                self._server = await loop.create_server(lambda: _StreamFace(self), *self.address)
        except OSError as exc:
            raise OSError(f"simulated vehicle: cannot open {self.kind}:{self.address[0]}:{self.address[1]}: "
                          f"{exc}") from exc

    def on_datagram(self, data: bytes, addr: Any) -> None:
        if self.deaf:
            return
        if self.kind == "udpin":
            self._peer = addr
        self.deliver(self._datagram_framer, self._datagram_framer.feed(data, end_of_datagram=True), addr)

    def deliver(self, framer: MavlinkFramer, messages: list[Any], peer: Any) -> None:
        if self.deaf:
            return
        for msg in messages:
            self.on_message(msg, peer)

    def forget(self, framer: MavlinkFramer) -> None:
        self._rx_bad_gone += _bad(framer)

    @property
    def rx_bad(self) -> int:
        """Frames that failed to decode (bad CRC, malformed, truncated, unknown id, bad signature)."""
        return self._rx_bad_gone + _bad(self._datagram_framer) + sum(_bad(c.framer) for c in self.clients)

    def local_address(self) -> tuple[str, int]:
        if self._udp is not None:
            sockname = self._udp.get_extra_info("sockname")
        else:
            assert self._server is not None
            sockname = self._server.sockets[0].getsockname()
        return str(sockname[0]), int(sockname[1])

    def send(self, data: bytes) -> None:
        if self._udp is not None:
            if self.kind == "udpout":
                self._udp.sendto(data)
            elif self._peer is not None:
                self._udp.sendto(data, self._peer)
            return
        for client in list(self.clients):
            if client.transport is not None and not client.transport.is_closing():
                client.transport.write(data)

    def drop_clients(self) -> None:
        for client in list(self.clients):
            if client.transport is not None:
                client.transport.abort()

    def close(self) -> None:
        if self._udp is not None:
            self._udp.close()
        if self._server is not None:
            self._server.close()
        self.drop_clients()


def _bad(framer: MavlinkFramer) -> int:
    return framer.bad_crc + framer.malformed + framer.truncated + framer.unknown
