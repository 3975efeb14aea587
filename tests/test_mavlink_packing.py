"""FramePacker makes exactly pymavlink's frames, signed or not; the link sends them as it sends a message."""

from __future__ import annotations

import asyncio
import struct
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drivers.mavlink.link import MavlinkLink
from drivers.mavlink.packing import FramePacker

#: Messages the daemon sends, and one whose values are often all zero (the payload's zeros stripped).
CLASSES = [mavlink.MAVLink_set_position_target_local_ned_message, mavlink.MAVLink_heartbeat_message,
           mavlink.MAVLink_command_long_message, mavlink.MAVLink_local_position_ned_message]

_INT_RANGES = {"int8_t": (-(2**7), 2**7 - 1), "uint8_t": (0, 2**8 - 1), "int16_t": (-(2**15), 2**15 - 1),
               "uint16_t": (0, 2**16 - 1), "int32_t": (-(2**31), 2**31 - 1), "uint32_t": (0, 2**32 - 1),
               "int64_t": (-(2**63), 2**63 - 1), "uint64_t": (0, 2**64 - 1)}
FLOATS = st.one_of(st.floats(width=32), st.just(0.0), st.sampled_from([float("nan"), float("inf"), -0.0]))


def field_values(message_class: Any) -> st.SearchStrategy[list[Any]]:
    parts: list[st.SearchStrategy[Any]] = []
    for kind in message_class.fieldtypes:
        if kind in ("float", "double"):
            parts.append(FLOATS)
        else:
            low, high = _INT_RANGES[kind]
            parts.append(st.one_of(st.just(0), st.integers(low, high)))
    return st.tuples(*parts).map(list)


def encoder(seq: int, system: int, component: int, signing: tuple[bytes, int, int] | None) -> Any:
    mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
    mav.seq = seq
    if signing is not None:
        mav.signing.secret_key, mav.signing.link_id, mav.signing.timestamp = signing
        mav.signing.sign_outgoing = True
    return mav


SIGNING = st.one_of(st.none(), st.tuples(st.binary(min_size=32, max_size=32), st.integers(0, 255),
                                          st.integers(0, 2**48 - 2)))


@settings(max_examples=300, deadline=None)
@given(data=st.data(), seq=st.integers(0, 255), system=st.integers(1, 255), component=st.integers(0, 255),
       signing=SIGNING)
def test_frames_are_pymavlinks_own(data: st.DataObject, seq: int, system: int, component: int,
                                   signing: tuple[bytes, int, int] | None) -> None:
    message_class = data.draw(st.sampled_from(CLASSES))
    values = data.draw(field_values(message_class))
    ours, theirs = encoder(seq, system, component, signing), encoder(seq, system, component, signing)
    expected = message_class(*values).pack(theirs)
    assert FramePacker(message_class).pack(ours, values) == expected
    assert ours.signing.timestamp == theirs.signing.timestamp  # one up when signing, as pymavlink's


def test_an_all_zero_payload_keeps_one_byte_and_decodes() -> None:
    packer = FramePacker(mavlink.MAVLink_local_position_ned_message)
    frame = packer.pack(encoder(7, 1, 1, None), [0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert frame[1] == 1  # payload length
    decoded = mavlink.MAVLink(None).decode(bytearray(frame))
    assert decoded.get_type() == "LOCAL_POSITION_NED" and decoded.x == 0.0 and decoded.get_seq() == 7


def test_values_a_field_cannot_hold_fail_as_pymavlink_fails() -> None:
    packer = FramePacker(mavlink.MAVLink_set_position_target_local_ned_message)
    good = [1, 1, 1, 8, 3527, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.1]
    for position, bad in ((4, 70000), (1, -1), (8, "fast"), (8, 1e300)):
        values = list(good)
        values[position] = bad
        with pytest.raises((struct.error, OverflowError)) as theirs:
            mavlink.MAVLink_set_position_target_local_ned_message(*values).pack(encoder(0, 1, 1, None))
        with pytest.raises((struct.error, OverflowError)) as ours:
            packer.pack(encoder(0, 1, 1, None), values)
        assert (type(ours.value), str(ours.value)) == (type(theirs.value), str(theirs.value))
    with pytest.raises(ValueError, match="15 values for 16 fields"):
        packer.pack(encoder(0, 1, 1, None), good[:-1])


def test_messages_with_text_or_arrays_are_not_taken() -> None:
    for message_class in (mavlink.MAVLink_statustext_message, mavlink.MAVLink_setup_signing_message,
                          mavlink.MAVLink_attitude_quaternion_message):
        with pytest.raises(ValueError, match="array or text"):
            FramePacker(message_class)


class Peer(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.frames: list[bytes] = []
        self.arrived = asyncio.Event()

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.frames.append(data)
        self.arrived.set()


def test_send_values_sends_counts_and_taps_as_send_does() -> None:
    values = [4321, 1, 1, 8, 3527, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, float("nan"), -0.25]
    packer = FramePacker(mavlink.MAVLink_set_position_target_local_ned_message)

    async def main() -> None:
        loop = asyncio.get_running_loop()
        transport, peer = await loop.create_datagram_endpoint(Peer, local_addr=("127.0.0.1", 0))
        port = transport.get_extra_info("sockname")[1]
        records: list[tuple[str, dict[str, Any]]] = []
        link = MavlinkLink(f"udpout:127.0.0.1:{port}", 1, 191, 1, 1, heartbeat_period_s=60.0,
                           tap=lambda topic, record: records.append((topic, record)))
        async with link:
            task = asyncio.create_task(link.run())
            try:
                await asyncio.sleep(0.05)  # the heartbeat sent at start
                before = dict(link.counters())
                sent_before = len(peer.frames)
                assert link.send(link.mav.set_position_target_local_ned_encode(*values))
                assert link.send_values(packer, values)
                async with asyncio.timeout(5.0):
                    while len(peer.frames) < sent_before + 2:
                        peer.arrived.clear()
                        await peer.arrived.wait()
            finally:
                await link.close()
                await asyncio.wait_for(task, 5.0)
        transport.close()
        by_send, by_values = peer.frames[sent_before:sent_before + 2]
        # The same frame but for the sequence number (one up) and so the CRC.
        assert by_values[:4] == by_send[:4] and by_values[4] == (by_send[4] + 1) % 256
        assert by_values[5:-2] == by_send[5:-2]
        decoded = mavlink.MAVLink(None).decode(bytearray(by_values))
        assert decoded.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and decoded.vx == 0.5
        assert link.counters()["tx_messages"] - before["tx_messages"] == 2
        tx = [record for topic, record in records if topic == "/mavlink/tx"][-2:]
        assert [r["seq"] for r in tx] == [by_send[4], by_values[4]]
        for record in tx:
            record.pop("seq")
            record.pop("t_monotonic_s")
        assert tx[0] == tx[1]
        assert tx[1]["fields"]["yaw"] is None and tx[1]["fields"]["yaw_rate"] == -0.25

    asyncio.run(main())


def test_send_values_on_a_closed_link_is_dropped_and_counted() -> None:
    packer = FramePacker(mavlink.MAVLink_heartbeat_message)
    link = MavlinkLink("udpout:127.0.0.1:9", 1, 191, 1, 1)
    assert not link.send_values(packer, [18, 8, 0, 0, 4, 3])
    assert link.counters()["tx_dropped"] == 1
