"""MAVLink 2 signing against the real ArduPilot Rover, on serial1 (serial0 is ArduPilot's trusted channel).

``neurotrack mavlink setup-signing`` stores the key; then our signed link is answered, our link refuses
the vehicle's frames when it holds another key, and the vehicle drops unsigned, wrongly signed and
replayed commands (it answers none of them).
"""

from __future__ import annotations

import asyncio
import os
import secrets
import time
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drivers.ardupilot.signing_setup import setup_signing
from drivers.interfaces import DriverTimeoutError
from drivers.mavlink import MavlinkLink
from drivers.mavlink.signing import SigningKey, timestamp_now
from service.cli import main as cli_main
from tests.sitl.conftest import Sitl

ACK_WAIT_S = 2.0


def write_key(path: Path, secret: bytes) -> Path:
    path.write_text(secret.hex() + "\n")
    os.chmod(path, 0o600)
    return path


def write_config(path: Path, endpoint: str, key_file: Path) -> Path:
    path.write_text(f"mavlink:\n  endpoint: {endpoint}\n  signing_key_file: {key_file}\n"
                    "pose_source: {kind: mavlink}\nactuator: {kind: mavlink}\n")
    return path


def raw_connection(sitl: Sitl) -> Any:
    """A blocking pymavlink connection on serial1, for hand-made frames; closed by the caller."""
    connection = mavutil.mavlink_connection(sitl.daemon_endpoint, source_system=245, source_component=190)
    if connection.wait_heartbeat(timeout=10.0) is None:
        raise AssertionError("no heartbeat on serial1")
    return connection


def request_frame(encoder: Any, confirmation: int = 0) -> bytes:
    """COMMAND_LONG MAV_CMD_REQUEST_MESSAGE(AUTOPILOT_VERSION) packed (and signed, if the encoder signs)."""
    frame: bytes = encoder.command_long_encode(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, confirmation,
                                               mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0).pack(encoder)
    encoder.seq = (encoder.seq + 1) % 256
    return frame


def answered(connection: Any, frame: bytes) -> bool:
    """Whether the vehicle acks the request in ``frame``."""
    while connection.recv_match(type="COMMAND_ACK", blocking=False) is not None:
        pass  # an ack of an earlier frame does not count
    connection.write(frame)
    deadline = time.monotonic() + ACK_WAIT_S
    while time.monotonic() < deadline:
        ack = connection.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
        if ack is not None and ack.command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            return True
    return False


def signed_encoder(secret: bytes, link_id: int) -> Any:
    encoder = mavlink.MAVLink(None, srcSystem=245, srcComponent=190)
    encoder.signing.secret_key = secret
    encoder.signing.sign_outgoing = True
    encoder.signing.link_id = link_id
    encoder.signing.timestamp = timestamp_now()
    return encoder


async def heartbeat_through(link: MavlinkLink, timeout_s: float) -> bool:
    heard = asyncio.Event()
    link.subscribe("HEARTBEAT", lambda msg, t: heard.set())
    async with link:
        task = asyncio.get_running_loop().create_task(link.run())
        try:
            async with asyncio.timeout(timeout_s):
                await heard.wait()
            return True
        except TimeoutError:
            return False
        finally:
            await link.close()
            await task


def test_setup_signing_command_then_only_signed_new_frames_are_answered(sitl: Sitl, tmp_path: Path) -> None:
    secret = secrets.token_bytes(32)
    key_file = write_key(tmp_path / "signing.key", secret)
    config = write_config(tmp_path / "daemon.yaml", sitl.daemon_endpoint, key_file)
    assert cli_main(["mavlink", "setup-signing", "--config", str(config)]) == 0

    connection = raw_connection(sitl)
    try:
        heartbeat = connection.recv_match(type="HEARTBEAT", blocking=True, timeout=3.0)
        assert heartbeat is not None
        assert heartbeat.get_msgbuf()[2] & mavlink.MAVLINK_IFLAG_SIGNED, "the vehicle does not sign"

        good = signed_encoder(secret, link_id=7)
        fresh = request_frame(good)
        assert answered(connection, fresh), "a correctly signed command got no answer"
        assert not answered(connection, fresh), "an exact replay was answered"
        unsigned = mavlink.MAVLink(None, srcSystem=245, srcComponent=190)
        assert not answered(connection, request_frame(unsigned)), "an unsigned command was answered"
        wrong = signed_encoder(secrets.token_bytes(32), link_id=8)
        assert not answered(connection, request_frame(wrong)), "a wrongly signed command was answered"
        # A replay with a new timestamp needs the key: the same encoder's next frame is answered.
        assert answered(connection, request_frame(good, confirmation=1))
    finally:
        connection.close()


def test_our_link_refuses_the_vehicle_when_it_signs_with_another_key(sitl: Sitl, tmp_path: Path) -> None:
    key = SigningKey(secrets.token_bytes(32))

    async def main() -> None:
        said = await setup_signing(sitl.daemon_endpoint, key, source_system=1, source_component=191)
        assert str(key) in said
        # The right key: the vehicle's heartbeats reach us.
        right = MavlinkLink(sitl.daemon_endpoint, 1, 191, 1, 1, signing_key=key)
        assert await heartbeat_through(right, 5.0)
        assert right.counters()["rx_bad_signature"] == 0
        # Another key: every frame of the vehicle is refused, none reaches a subscriber.
        other = MavlinkLink(sitl.daemon_endpoint, 1, 191, 1, 1, signing_key=SigningKey(secrets.token_bytes(32)))
        assert not await heartbeat_through(other, 3.0)
        counters = other.counters()
        assert counters["rx_bad_signature"] > 0 and counters["rx_bad_signature"] == counters["rx_messages"]
        # And it does not answer us either.
        async with other_link(sitl, SigningKey(secrets.token_bytes(32))) as link:
            with pytest.raises(DriverTimeoutError):
                await link.command_long(mavlink.MAV_CMD_REQUEST_MESSAGE,
                                        (mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,), timeout_s=0.5, retries=1)

    asyncio.run(asyncio.wait_for(main(), 60.0))


class other_link:
    """A running link with ``key`` on serial1 (``async with``)."""

    def __init__(self, sitl: Sitl, key: SigningKey) -> None:
        self.link = MavlinkLink(sitl.daemon_endpoint, 1, 191, 1, 1, signing_key=key)
        self.task: asyncio.Task[None] | None = None

    async def __aenter__(self) -> MavlinkLink:
        await self.link.open()
        self.task = asyncio.get_running_loop().create_task(self.link.run())
        return self.link

    async def __aexit__(self, *exc: object) -> None:
        await self.link.close()
        assert self.task is not None
        await self.task
