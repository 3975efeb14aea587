"""MAVLink 2 signing: the key file, the timestamp rules, and the key never leaving the process."""

from __future__ import annotations

import asyncio
import logging
import os
import secrets
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drivers.interfaces import DriverInitError, DriverOperationError, DriverTimeoutError
from drivers.mavlink import MavlinkLink
from drivers.mavlink.signing import (
    NEW_STREAM_WINDOW,
    Signer,
    SigningKey,
    SigningKeyError,
    load_key,
    timestamp_now,
)
from service.config import CONFIG_DIR, DaemonConfig, parse_model
from sim.mavlink_vehicle import SimulatedRover, VehicleSimOptions


def key_file(path: Path, content: bytes | str, mode: int = 0o600) -> Path:
    if isinstance(content, str):
        path.write_text(content)
    else:
        path.write_bytes(content)
    os.chmod(path, mode)
    return path


# --- The key file ----------------------------------------------------------------------------

def test_a_hex_or_raw_key_file_is_read(tmp_path: Path) -> None:
    secret = secrets.token_bytes(32)
    assert load_key(key_file(tmp_path / "hex", secret.hex() + "\n")).secret == secret
    assert load_key(key_file(tmp_path / "raw", secret)).secret == secret


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o660])
def test_a_key_file_others_can_read_is_refused_with_the_fix(tmp_path: Path, mode: int) -> None:
    secret = secrets.token_bytes(32)
    path = key_file(tmp_path / "k", secret.hex(), mode)
    with pytest.raises(SigningKeyError, match=f"mode {mode:04o}.*chmod 600") as error:
        load_key(path)
    assert secret.hex() not in str(error.value)


@pytest.mark.parametrize(("content", "why"), [
    ("abc", "expected 64 hex digits"), ("zz" * 32, "expected 64 hex digits"), ("00" * 32, "all-zero"),
])
def test_a_key_file_that_is_not_a_key_is_refused(tmp_path: Path, content: str, why: str) -> None:
    with pytest.raises(SigningKeyError, match=why):
        load_key(key_file(tmp_path / "k", content))


def test_a_missing_key_file_names_it(tmp_path: Path) -> None:
    with pytest.raises(SigningKeyError, match=str(tmp_path / "absent")):
        load_key(tmp_path / "absent")


def test_the_key_never_shows_in_its_repr_or_str() -> None:
    key = SigningKey(secrets.token_bytes(32))
    for text in (repr(key), str(key), f"{key}"):
        assert key.secret.hex() not in text and str(key.secret) not in text
    assert key.fingerprint in str(key)


def test_a_bad_key_file_in_the_config_fails_before_any_device_is_touched(tmp_path: Path) -> None:
    from service.wiring import assemble

    path = key_file(tmp_path / "k", secrets.token_bytes(32).hex(), 0o644)
    config = parse_model(DaemonConfig, {"pose_source": {"kind": "mavlink"}, "actuator": {"kind": "mavlink"},
                                        "mavlink": {"signing_key_file": str(path)}}, "test")
    with pytest.raises(DriverInitError, match="chmod 600"):
        assemble(config, CONFIG_DIR)


# --- Timestamps and streams ------------------------------------------------------------------

def signed_frame(secret: bytes, timestamp: int, link_id: int = 0, sysid: int = 1) -> bytes:
    encoder = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
    encoder.signing.secret_key = secret
    encoder.signing.sign_outgoing = True
    encoder.signing.link_id = link_id
    encoder.signing.timestamp = timestamp
    frame: bytes = encoder.heartbeat_encode(0, 0, 0, 0, 0).pack(encoder)
    return frame


def test_streams_go_forward_and_a_new_one_may_start_at_most_a_minute_behind() -> None:
    secret = secrets.token_bytes(32)
    signer = Signer(SigningKey(secret), mavlink.MAVLink(None, 1, 191), link_id=1)
    now = signer.timestamp
    assert signer.check(signed_frame(secret, now + 100)) is None
    assert signer.check(signed_frame(secret, now + 100)) == "replayed"
    assert signer.check(signed_frame(secret, now + 99)) == "replayed"
    assert signer.check(signed_frame(secret, now + 101)) is None
    # Ours follows the highest accepted, so our own frames are never older than the vehicle's.
    assert signer.timestamp >= now + 101
    # Another stream (link id) is its own, but may not start more than a minute behind us.
    assert signer.check(signed_frame(secret, signer.timestamp - NEW_STREAM_WINDOW + 10, link_id=2)) is None
    assert signer.check(signed_frame(secret, signer.timestamp - NEW_STREAM_WINDOW - 10, link_id=3)) \
        == "stale_new_stream"
    assert signer.rejected == {"replayed": 2, "stale_new_stream": 1}


def test_a_vehicle_far_ahead_of_the_clock_moves_our_timestamp_up_and_it_never_goes_back() -> None:
    """ArduPilot starts a minute past its stored timestamp at each boot: it may be ahead of our clock."""
    secret = secrets.token_bytes(32)
    encoder = mavlink.MAVLink(None, 1, 191)
    signer = Signer(SigningKey(secret), encoder, link_id=1)
    ahead = timestamp_now() + 10 * NEW_STREAM_WINDOW
    assert signer.check(signed_frame(secret, ahead)) is None
    signer.before_send()
    assert encoder.signing.timestamp >= ahead  # not pulled back to the wall clock
    frame = encoder.heartbeat_encode(0, 0, 0, 0, 0).pack(encoder)
    assert int.from_bytes(frame[-12:-6], "little") >= ahead


def test_unsigned_and_mavlink1_frames_are_unsigned() -> None:
    signer = Signer(SigningKey(secrets.token_bytes(32)), mavlink.MAVLink(None, 1, 191), link_id=1)
    v2 = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    assert signer.check(v2.heartbeat_encode(0, 0, 0, 0, 0).pack(v2)) == "unsigned"
    assert signer.check(v2.heartbeat_encode(0, 0, 0, 0, 0).pack(v2, force_mavlink1=True)) == "unsigned"


# --- The key stays in the process ------------------------------------------------------------

def test_a_signed_link_never_logs_nor_taps_the_key(caplog: pytest.LogCaptureFixture) -> None:
    secret = secrets.token_bytes(32)
    records: list[tuple[str, dict[str, Any]]] = []

    async def main() -> None:
        link = MavlinkLink("udpin:127.0.0.1:0", 1, 191, 1, 1, heartbeat_period_s=0.05,
                           tap=lambda topic, record: records.append((topic, record)),
                           signing_key=SigningKey(secret))
        heard = asyncio.Event()
        link.subscribe("HEARTBEAT", lambda msg, t: heard.set())
        async with link:
            task = asyncio.create_task(link.run())
            address = link.local_address()
            assert address is not None
            options = VehicleSimOptions(endpoint=f"udpout:127.0.0.1:{address[1]}", startup_delay_s=0.1,
                                        signing_key=secret)
            async with SimulatedRover(options) as rover:
                await asyncio.wait_for(heard.wait(), 10.0)
                link.send(link.mav.setup_signing_encode(1, 1, list(secret), timestamp_now()))
                await asyncio.sleep(0.2)
                assert rover.refused == {}  # it took every frame of ours
            await link.close()
            await task

    with caplog.at_level(logging.DEBUG):
        asyncio.run(asyncio.wait_for(main(), 30.0))
    text = "\n".join(record.getMessage() for record in caplog.records) + repr(records)
    assert secret.hex() not in text and str(list(secret)) not in text and repr(secret) not in text
    setups = [record for topic, record in records if record["msg_type"] == "SETUP_SIGNING"]
    assert setups and setups[0]["fields"]["secret_key"] == "<not recorded>"


# --- Setting the key up on the vehicle (the simulated one here; the real one in tests/sitl) -----

def free_tcp_port() -> int:
    import socket

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def test_setup_signing_stores_the_key_proves_it_and_turns_it_off_again() -> None:
    from drivers.ardupilot.signing_setup import disable_signing, setup_signing

    key, other = SigningKey(secrets.token_bytes(32)), SigningKey(secrets.token_bytes(32))
    port = free_tcp_port()
    endpoint = f"tcp:127.0.0.1:{port}"

    async def main() -> None:
        async with SimulatedRover(VehicleSimOptions(endpoint=f"tcpin:127.0.0.1:{port}", startup_delay_s=0.1)) as rover:
            said = await setup_signing(endpoint, key, timeout_s=3.0)
            assert key.fingerprint in said
            assert rover.received["SETUP_SIGNING"] >= 1
            # Signing now: with a wrong current key nothing is accepted either way, and it says why.
            with pytest.raises(DriverTimeoutError, match="signed with another key"):
                # Long enough for its 1 Hz streams to bring frames to tell by, on a loaded machine.
                await setup_signing(endpoint, other, current_key=SigningKey(secrets.token_bytes(32)),
                                    timeout_s=3.0)
            assert rover.refused["bad_signature"] >= 1  # what the wrong key sent was dropped
            # Changing the key takes the current one.
            await setup_signing(endpoint, other, current_key=key, timeout_s=3.0)
            # Armed: refused before anything is sent.
            rover.armed = True
            with pytest.raises(DriverOperationError, match="armed"):
                await setup_signing(endpoint, key, current_key=other, timeout_s=3.0)
            rover.armed = False
            assert "no longer signs" in await disable_signing(endpoint, other, timeout_s=3.0)
            link = MavlinkLink(endpoint, 255, 190, 1, 1, signing_key=key)
            heard = asyncio.Event()
            link.subscribe("HEARTBEAT", lambda msg, t: heard.set())
            async with link:
                task = asyncio.create_task(link.run())
                with pytest.raises(TimeoutError):
                    await asyncio.wait_for(heard.wait(), 3.0)
                assert link.counters()["rx_unsigned"] > 0  # it sends unsigned again
                await link.close()
                await task

    asyncio.run(asyncio.wait_for(main(), 60.0))
