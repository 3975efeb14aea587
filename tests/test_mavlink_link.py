"""MavlinkLink over real loopback sockets and a real pty: round trips, bad input, reconnects.

The other end is raw pymavlink encoding on plain asyncio sockets, not the link itself.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import socket
from collections.abc import AsyncIterator, Callable, Coroutine
from typing import Any, cast

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drivers.interfaces import DriverInitError, DriverTimeoutError
from drivers.mavlink import MavlinkFramer, MavlinkLink, parse_endpoint

VEHICLE = (1, 1)
US = (1, 191)
GUARD_S = 10.0


def run(coro: Coroutine[Any, Any, Any], timeout_s: float = 30.0) -> Any:
    return asyncio.run(asyncio.wait_for(coro, timeout_s))


def encoder(sysid: int = VEHICLE[0], compid: int = VEHICLE[1]) -> Any:
    return mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)


def heartbeat_bytes(mav: Any, custom_mode: int = 15) -> bytes:
    data: bytes = mav.heartbeat_encode(mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                       mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode,
                                       mavlink.MAV_STATE_ACTIVE).pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return data


def pack(mav: Any, msg: Any) -> bytes:
    data: bytes = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return data


def new_link(endpoint: str, **kwargs: Any) -> MavlinkLink:
    return MavlinkLink(endpoint, US[0], US[1], VEHICLE[0], VEHICLE[1], **kwargs)


@contextlib.asynccontextmanager
async def running(link: MavlinkLink) -> AsyncIterator[MavlinkLink]:
    async with link:
        task = asyncio.create_task(link.run())
        try:
            yield link
        finally:
            await link.close()
            await asyncio.wait_for(task, GUARD_S)  # run() ends by itself once closed


class Collector:
    """Subscribes to message types and lets a test wait for a count."""

    def __init__(self, link: MavlinkLink, *msg_types: str) -> None:
        self.messages: list[Any] = []
        self._arrived = asyncio.Event()
        for msg_type in msg_types:
            link.subscribe(msg_type, self._on)

    def _on(self, msg: Any, t: float) -> None:
        self.messages.append(msg)
        self._arrived.set()

    async def wait_for(self, predicate: Callable[[list[Any]], bool]) -> None:
        async with asyncio.timeout(GUARD_S):
            while not predicate(self.messages):
                self._arrived.clear()
                await self._arrived.wait()


class UdpPeer(asyncio.DatagramProtocol):
    """A plain UDP socket on the other side, decoding with its own pymavlink parser."""

    def __init__(self) -> None:
        self.received: list[tuple[Any, Any]] = []
        self.arrived = asyncio.Event()
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.DatagramTransport, transport)

    def datagram_received(self, data: bytes, addr: Any) -> None:
        parser = mavlink.MAVLink(None)
        for msg in parser.parse_buffer(data) or ():
            self.received.append((msg, addr))
        self.arrived.set()

    async def wait_for(self, msg_type: str) -> tuple[Any, Any]:
        async with asyncio.timeout(GUARD_S):
            while True:
                for msg, addr in self.received:
                    if msg.get_type() == msg_type:
                        return msg, addr
                self.arrived.clear()
                await self.arrived.wait()

    @property
    def port(self) -> int:
        assert self.transport is not None
        return int(self.transport.get_extra_info("sockname")[1])


async def udp_peer(**kwargs: Any) -> UdpPeer:
    loop = asyncio.get_running_loop()
    _, peer = await loop.create_datagram_endpoint(UdpPeer, **kwargs)
    return peer


# --- Endpoints -----------------------------------------------------------------------------

def test_endpoint_strings_parse_like_pymavlink() -> None:
    assert parse_endpoint("udpin:0.0.0.0:14550").kind == "udpin"
    assert parse_endpoint("udpout:127.0.0.1:14551").port == 14551
    tcp = parse_endpoint("tcp:127.0.0.1:5760")
    assert (tcp.kind, tcp.host, tcp.port) == ("tcp", "127.0.0.1", 5760)
    serial = parse_endpoint("/dev/serial/by-id/usb-ArduPilot:115200")
    assert (serial.kind, serial.device, serial.baud) == ("serial", "/dev/serial/by-id/usb-ArduPilot", 115200)


@pytest.mark.parametrize("text, complaint", [
    ("tcp:127.0.0.1", "expected tcp:HOST:PORT"),
    ("udpout:127.0.0.1:70000", "outside"),
    ("udp:127.0.0.1:14550", "not supported"),
    ("/dev/ttyACM0:123", "baud rate 123"),
    ("/dev/ttyACM0", "expected one of"),
])
def test_bad_endpoint_strings_say_what_is_wrong(text: str, complaint: str) -> None:
    with pytest.raises(ValueError, match=complaint):
        parse_endpoint(text)


def test_constructor_rejects_bad_ids() -> None:
    with pytest.raises(ValueError, match="target_system"):
        MavlinkLink("udpin:127.0.0.1:0", 1, 191, 0, 1)


# --- Round trips ---------------------------------------------------------------------------

def test_udpin_delivers_and_replies_to_the_vehicle() -> None:
    async def main() -> None:
        async with running(new_link("udpin:127.0.0.1:0", heartbeat_period_s=0.05)) as link:
            address = link.local_address()
            assert address is not None
            heartbeats = Collector(link, "HEARTBEAT")
            peer = await udp_peer(remote_addr=address)
            assert peer.transport is not None
            peer.transport.sendto(heartbeat_bytes(encoder()))
            await heartbeats.wait_for(lambda m: len(m) >= 1)
            assert heartbeats.messages[0].custom_mode == 15
            # udpin answers whoever the vehicle spoke from: our own heartbeat reaches the peer.
            ours, _ = await peer.wait_for("HEARTBEAT")
            assert (ours.get_srcSystem(), ours.get_srcComponent()) == US
            assert ours.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER
            assert ours.autopilot == mavlink.MAV_AUTOPILOT_INVALID

    run(main())


def test_udpin_keeps_answering_the_target_not_a_gcs() -> None:
    async def main() -> None:
        async with running(new_link("udpin:127.0.0.1:0", heartbeat_period_s=0.05)) as link:
            address = link.local_address()
            assert address is not None
            vehicle = await udp_peer(remote_addr=address)
            gcs = await udp_peer(remote_addr=address)
            assert vehicle.transport is not None and gcs.transport is not None
            vehicle.transport.sendto(heartbeat_bytes(encoder()))
            await vehicle.wait_for("HEARTBEAT")
            gcs.transport.sendto(heartbeat_bytes(encoder(255, 190)))
            await asyncio.sleep(0.3)  # several of our heartbeats go out meanwhile
            vehicle.received.clear()
            await vehicle.wait_for("HEARTBEAT")
            assert gcs.received == []
            # Bound to the vehicle's address: the GCS's datagram is dropped unread.
            assert link.counters()["rx_other_address"] == 1

    run(main())


def test_udpout_round_trip() -> None:
    async def main() -> None:
        peer = await udp_peer(local_addr=("127.0.0.1", 0))
        async with running(new_link(f"udpout:127.0.0.1:{peer.port}", heartbeat_period_s=0.05)) as link:
            ours, link_address = await peer.wait_for("HEARTBEAT")
            assert ours.get_srcComponent() == US[1]
            heartbeats = Collector(link, "HEARTBEAT")
            assert peer.transport is not None
            peer.transport.sendto(heartbeat_bytes(encoder(), custom_mode=4), link_address)
            await heartbeats.wait_for(lambda m: len(m) >= 1)
            assert heartbeats.messages[0].custom_mode == 4
        assert peer.transport is not None
        peer.transport.close()

    run(main())


class TcpVehicle:
    """A TCP server speaking raw MAVLink; ``drop()`` closes the current client."""

    def __init__(self) -> None:
        self.connections = 0
        self.writers: list[asyncio.StreamWriter] = []
        self.received: list[Any] = []
        self.connected = asyncio.Event()
        self.server: asyncio.Server | None = None

    async def start(self) -> int:
        self.server = await asyncio.start_server(self._client, "127.0.0.1", 0)
        return int(self.server.sockets[0].getsockname()[1])

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connections += 1
        self.writers.append(writer)
        self.connected.set()
        parser = mavlink.MAVLink(None)
        with contextlib.suppress(ConnectionError):
            while data := await reader.read(4096):
                self.received.extend(parser.parse_buffer(data) or ())

    def write(self, data: bytes) -> None:
        self.writers[-1].write(data)

    def drop(self) -> None:
        self.writers[-1].close()

    async def stop(self) -> None:
        for writer in self.writers:
            writer.close()
        assert self.server is not None
        self.server.close()


def test_tcp_round_trip_and_reconnect_after_the_link_drops() -> None:
    async def main() -> None:
        vehicle = TcpVehicle()
        port = await vehicle.start()
        async with running(new_link(f"tcp:127.0.0.1:{port}", heartbeat_period_s=0.05)) as link:
            heartbeats = Collector(link, "HEARTBEAT")
            await asyncio.wait_for(vehicle.connected.wait(), GUARD_S)
            vehicle.write(heartbeat_bytes(encoder()))
            await heartbeats.wait_for(lambda m: len(m) == 1)
            vehicle.connected.clear()
            vehicle.drop()
            await asyncio.wait_for(vehicle.connected.wait(), GUARD_S)
            vehicle.write(heartbeat_bytes(encoder(), custom_mode=4))
            await heartbeats.wait_for(lambda m: len(m) == 2)
            assert heartbeats.messages[1].custom_mode == 4
            counters = link.counters()
            assert counters["tcp_connects"] == 2
            assert counters["tcp_disconnects"] == 1
            assert any(m.get_type() == "HEARTBEAT" for m in vehicle.received)
        await vehicle.stop()

    run(main())


def test_tcp_starts_before_the_vehicle_listens_and_send_does_not_block() -> None:
    async def main() -> None:
        with socket.socket() as probe:  # a port with nobody listening (yet)
            probe.bind(("127.0.0.1", 0))
            port = probe.getsockname()[1]
        link = new_link(f"tcp:127.0.0.1:{port}")
        async with running(link):
            assert not link.send(link.mav.heartbeat_encode(18, 8, 0, 0, 4))
            assert link.counters()["tx_dropped"] >= 1
            connected = asyncio.Event()
            server = await asyncio.start_server(lambda r, w: connected.set(), "127.0.0.1", port)
            await asyncio.wait_for(connected.wait(), GUARD_S)  # the link kept trying in the background
            server.close()

    run(main())


def test_serial_over_a_pty_pair() -> None:
    async def main() -> None:
        master, slave = os.openpty()
        os.set_blocking(master, False)
        try:
            link = new_link(f"{os.ttyname(slave)}:115200", heartbeat_period_s=0.05)
            async with running(link):
                heartbeats = Collector(link, "HEARTBEAT")
                os.write(master, heartbeat_bytes(encoder()) + b"\x00\x11garbage" + heartbeat_bytes(encoder()))
                await heartbeats.wait_for(lambda m: len(m) == 2)
                parser = mavlink.MAVLink(None)
                ours: list[Any] = []
                async with asyncio.timeout(GUARD_S):
                    while not ours:
                        await asyncio.sleep(0.05)
                        with contextlib.suppress(BlockingIOError):
                            ours += [m for m in parser.parse_buffer(os.read(master, 4096)) or ()
                                     if m.get_type() == "HEARTBEAT"]
                assert ours[0].get_srcComponent() == US[1]
                assert link.counters()["rx_garbage_bytes"] == 9
        finally:
            os.close(master)
            os.close(slave)

    run(main())


def test_missing_serial_device_is_an_init_error() -> None:
    async def main() -> None:
        link = new_link("/dev/does-not-exist-neurotrack:57600")
        with pytest.raises(DriverInitError, match="does-not-exist"):
            await link.open()
        await link.close()
        await link.close()  # twice is harmless

    run(main())


def test_a_bound_udp_port_is_an_init_error() -> None:
    async def main() -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
            taken.bind(("127.0.0.1", 0))
            link = new_link(f"udpin:127.0.0.1:{taken.getsockname()[1]}")
            with pytest.raises(DriverInitError, match="cannot open the UDP socket"):
                await link.open()

    run(main())


# --- Bad input -----------------------------------------------------------------------------

def _bad_crc(mav: Any) -> bytes:
    frame = bytearray(heartbeat_bytes(mav))
    frame[-1] ^= 0xFF
    return bytes(frame)


def _foreign_messages() -> list[bytes]:
    return [
        heartbeat_bytes(encoder(2, 1)),                      # another vehicle
        heartbeat_bytes(encoder(1, 154)),                    # another component of our vehicle
        heartbeat_bytes(encoder(255, 190)),                  # a GCS: not an error, just not ours
        pack(encoder(), encoder().command_ack_encode(400, 0, 0, 0, 255, 190)),  # an ack for the GCS
    ]


def test_bad_input_over_udp_is_counted_and_ignored() -> None:
    async def main() -> None:
        async with running(new_link("udpin:127.0.0.1:0")) as link:
            address = link.local_address()
            assert address is not None
            collector = Collector(link, "HEARTBEAT", "COMMAND_ACK")
            peer = await udp_peer(remote_addr=address)
            assert peer.transport is not None
            mav = encoder()
            good = heartbeat_bytes(mav)
            datagrams = [
                b"\x01\x02\x03 not mavlink",
                _bad_crc(mav),
                good[:-5],                              # truncated, alone in its datagram
                good[:7] + heartbeat_bytes(mav),        # truncated, then a good frame
                b"\xfd\x09\xf0" + bytes(18),            # unknown incompatibility flags
                *_foreign_messages(),
                heartbeat_bytes(mav),
            ]
            for datagram in datagrams:
                peer.transport.sendto(datagram)
            await collector.wait_for(lambda m: len(m) == 2)
            await asyncio.sleep(0.1)
            counters = link.counters()
            assert [m.get_type() for m in collector.messages] == ["HEARTBEAT", "HEARTBEAT"]
            assert counters["rx_garbage_bytes"] >= len(b"\x01\x02\x03 not mavlink")
            assert counters["rx_bad_crc"] >= 1
            assert counters["rx_truncated"] == 1      # alone in its datagram
            assert counters["rx_unknown_msgid"] >= 1  # cut short, running into the next frame
            assert counters["rx_malformed"] >= 1
            assert counters["rx_other_system"] == 2
            assert counters["rx_other_component"] == 1
            assert counters["rx_not_for_us"] == 1

    run(main())


def test_bad_input_over_tcp_resyncs_on_the_next_frame() -> None:
    async def main() -> None:
        vehicle = TcpVehicle()
        port = await vehicle.start()
        async with running(new_link(f"tcp:127.0.0.1:{port}")) as link:
            heartbeats = Collector(link, "HEARTBEAT")
            await asyncio.wait_for(vehicle.connected.wait(), GUARD_S)
            mav = encoder()
            stream = (b"junk" + _bad_crc(mav) + heartbeat_bytes(mav)[:9]  # cut short inside the payload
                      + heartbeat_bytes(mav) + b"".join(_foreign_messages()) + heartbeat_bytes(mav))
            for i in range(0, len(stream), 7):  # in small pieces, as a serial line would
                vehicle.write(stream[i:i + 7])
                await asyncio.sleep(0)
            await heartbeats.wait_for(lambda m: len(m) == 2)
            counters = link.counters()
            assert counters["rx_bad_crc"] >= 1        # the corrupted frame
            assert counters["rx_unknown_msgid"] >= 1  # the one cut short, read into the next
            assert counters["rx_other_system"] == 2
        await vehicle.stop()

    run(main())


@settings(max_examples=60, deadline=None)
@given(
    pieces=st.lists(st.one_of(st.integers(0, 5).map(lambda n: ("frame", n)),
                              st.binary(min_size=1, max_size=40).filter(lambda b: b"\xfd" not in b
                                                                        and b"\xfe" not in b)
                              .map(lambda b: ("junk", b))), max_size=20),
    cut=st.integers(1, 9),
)
def test_framer_finds_every_frame_between_junk_in_any_chunking(pieces: list[Any], cut: int) -> None:
    mav = encoder()
    stream = b""
    expected = []
    for kind, value in pieces:
        if kind == "frame":
            stream += heartbeat_bytes(mav, custom_mode=value)
            expected.append(value)
        else:
            stream += value
    framer = MavlinkFramer(mavlink.MAVLink(None))
    decoded = []
    for i in range(0, len(stream), cut):
        decoded += [m.custom_mode for m in framer.feed(stream[i:i + cut])]
    assert decoded == expected
    assert framer.bad_crc == 0


def test_a_failing_subscriber_does_not_stop_delivery() -> None:
    async def main() -> None:
        async with running(new_link("udpin:127.0.0.1:0")) as link:
            address = link.local_address()
            assert address is not None

            def broken(msg: Any, t: float) -> None:
                raise RuntimeError("subscriber bug")

            link.subscribe("HEARTBEAT", broken)
            heartbeats = Collector(link, "HEARTBEAT")
            peer = await udp_peer(remote_addr=address)
            assert peer.transport is not None
            for _ in range(3):
                peer.transport.sendto(heartbeat_bytes(encoder()))
            await heartbeats.wait_for(lambda m: len(m) == 3)
            assert link.counters()["callback_errors"] == 3

    run(main())


# --- Commands and the tap ------------------------------------------------------------------

class AckingVehicle(UdpPeer):
    """Answers COMMAND_LONG with COMMAND_ACK, from the n-th try on (confirmation >= n)."""

    def __init__(self, answer_from_try: int, results: list[int]) -> None:
        super().__init__()
        self.answer_from_try = answer_from_try
        self.results = results
        self.tries: list[int] = []
        self.mav = encoder()

    def datagram_received(self, data: bytes, addr: Any) -> None:
        for msg in mavlink.MAVLink(None).parse_buffer(data) or ():
            if msg.get_type() != "COMMAND_LONG":
                continue
            self.tries.append(msg.confirmation)
            if msg.confirmation + 1 >= self.answer_from_try:
                assert self.transport is not None
                for result in self.results:
                    self.transport.sendto(pack(self.mav, self.mav.command_ack_encode(
                        msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())), addr)


def test_command_long_resends_until_acked() -> None:
    async def main() -> None:
        loop = asyncio.get_running_loop()
        _, vehicle = await loop.create_datagram_endpoint(
            lambda: AckingVehicle(answer_from_try=2, results=[mavlink.MAV_RESULT_IN_PROGRESS,
                                                              mavlink.MAV_RESULT_ACCEPTED]),
            local_addr=("127.0.0.1", 0))
        async with running(new_link(f"udpout:127.0.0.1:{vehicle.port}")) as link:
            result = await link.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1,), timeout_s=0.3, retries=3)
            assert result == mavlink.MAV_RESULT_ACCEPTED
            assert vehicle.tries == [0, 1]  # resent once, with confirmation counting up

    run(main())


def test_command_long_times_out_with_a_clear_error() -> None:
    async def main() -> None:
        loop = asyncio.get_running_loop()
        _, vehicle = await loop.create_datagram_endpoint(
            lambda: AckingVehicle(answer_from_try=99, results=[]), local_addr=("127.0.0.1", 0))
        async with running(new_link(f"udpout:127.0.0.1:{vehicle.port}")) as link:
            with pytest.raises(DriverTimeoutError, match=r"MAV_CMD_DO_SET_MODE.*3 tries"):
                await link.command_long(mavlink.MAV_CMD_DO_SET_MODE, (1, 15), timeout_s=0.1, retries=2)
            assert vehicle.tries == [0, 1, 2]

    run(main())


def test_tap_records_rx_and_tx_with_fields() -> None:
    async def main() -> None:
        records: list[tuple[str, dict[str, Any]]] = []
        link = new_link("udpin:127.0.0.1:0", tap=lambda topic, record: records.append((topic, record)),
                        heartbeat_period_s=0.05)
        async with running(link):
            address = link.local_address()
            assert address is not None
            heartbeats = Collector(link, "HEARTBEAT")
            peer = await udp_peer(remote_addr=address)
            assert peer.transport is not None
            mav = encoder()
            peer.transport.sendto(pack(mav, mav.attitude_encode(1234, 0.0, 0.0, float("nan"), 0.0, 0.0, 0.5)))
            peer.transport.sendto(heartbeat_bytes(mav))
            await heartbeats.wait_for(lambda m: len(m) == 1)
            await peer.wait_for("HEARTBEAT")
        rx = [r for topic, r in records if topic == "/mavlink/rx"]
        tx = [r for topic, r in records if topic == "/mavlink/tx"]
        attitude = next(r for r in rx if r["msg_type"] == "ATTITUDE")
        assert (attitude["sysid"], attitude["compid"]) == VEHICLE
        assert attitude["fields"]["time_boot_ms"] == 1234
        assert attitude["fields"]["yaw"] is None  # NaN is not JSON
        assert isinstance(attitude["t_monotonic_s"], float)
        ours = next(r for r in tx if r["msg_type"] == "HEARTBEAT")
        assert (ours["sysid"], ours["compid"]) == US
        assert ours["fields"]["type"] == mavlink.MAV_TYPE_ONBOARD_CONTROLLER

    run(main())


def test_close_ends_run_and_is_safe_twice() -> None:
    async def main() -> None:
        link = new_link("udpin:127.0.0.1:0")
        await link.open()
        task = asyncio.create_task(link.run())
        await asyncio.sleep(0.05)
        await link.close()
        await link.close()
        await asyncio.wait_for(task, GUARD_S)
        assert not link.send(link.mav.heartbeat_encode(18, 8, 0, 0, 4))

    run(main())
