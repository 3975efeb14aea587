"""Attacks and faults on the MAVLink side, on real loopback sockets.

The daemon listens on ``udpin``; the simulated vehicle sends to it from its own port (as SITL's
``--out`` does); an attacker sends from another port, claiming system 1 component 1. Each attack
that once worked is tried here and must fail: a spoofed HEARTBEAT in HOLD, a 50 Hz flood to move
the reply address, a mission answered by the attacker, a spoofed LOCAL_POSITION_NED with an older
``time_boot_ms``. With signing on, an attacker who gets there first, or who shares the vehicle's very
address (SO_REUSEPORT), gets nowhere either.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import math
import secrets
import socket
from collections.abc import AsyncIterator, Callable
from typing import Any, cast

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drivers.mavlink import MavlinkLink
from drivers.mavlink.signing import SigningKey, timestamp_now
from service.cli import run_daemon
from service.config import CONFIG_DIR
from service.runtime import RunSummary
from sim.mavlink_vehicle import SimulatedRover, offset_location_e7
from tests.daemon_harness import Observer
from tests.test_daemon_mavlink import MISSION_LOCAL, daemon_config, vehicle_options

MODE_HOLD, MODE_GUIDED = 4, 15
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
ATTACKER_PATH_LOCAL = [(-6.0, -6.0), (-12.0, 0.0)]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


class Attacker(asyncio.DatagramProtocol):
    """A UDP sender claiming to be system 1 component 1 (ArduPilot), counting what it gets back."""

    def __init__(self, secret: bytes | None = None) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        if secret is not None:
            self.mav.signing.secret_key = secret
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = 1
            self.mav.signing.timestamp = timestamp_now()
        self.transport: asyncio.DatagramTransport | None = None
        self.received_datagrams = 0

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.DatagramTransport, transport)

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.received_datagrams += 1

    def send(self, msg: Any) -> None:
        assert self.transport is not None
        self.transport.sendto(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256

    def heartbeat(self, custom_mode: int) -> Any:
        return self.mav.heartbeat_encode(mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                         ARMED, custom_mode, mavlink.MAV_STATE_ACTIVE)

    def local_position(self, time_boot_ms: int, x_m: float, y_m: float) -> Any:
        return self.mav.local_position_ned_encode(time_boot_ms, x_m, y_m, 0.0, 0.0, 0.0, 0.0)

    def attitude(self, time_boot_ms: int) -> Any:
        return self.mav.attitude_encode(time_boot_ms, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0)

    def mission(self, target_system: int = 1, target_component: int = 191) -> list[Any]:
        """Its own mission, as MISSION_COUNT and MISSION_ITEM_INT answers to whoever asks."""
        lat_e7, lon_e7 = VehicleOrigin.e7()
        items = [self.mav.mission_count_encode(target_system, target_component, len(ATTACKER_PATH_LOCAL) + 1, 0)]
        for seq, (x, y) in enumerate([(0.0, 0.0), *ATTACKER_PATH_LOCAL]):
            lat, lon = offset_location_e7(lat_e7, lon_e7, x, y)
            items.append(self.mav.mission_item_int_encode(
                target_system, target_component, seq, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                mavlink.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0, lat, lon, 0.0, 0))
        return items


class VehicleOrigin:
    @staticmethod
    def e7() -> tuple[int, int]:
        return vehicle_options(1).origin_e7


@contextlib.asynccontextmanager
async def attacker_at(port: int, *, secret: bytes | None = None, reuse_port_of: int | None = None
                      ) -> AsyncIterator[Attacker]:
    loop = asyncio.get_running_loop()
    attacker = Attacker(secret)
    if reuse_port_of is None:
        transport, _ = await loop.create_datagram_endpoint(lambda: attacker, remote_addr=("127.0.0.1", port))
    else:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        sock.bind(("127.0.0.1", reuse_port_of))
        sock.connect(("127.0.0.1", port))
        transport, _ = await loop.create_datagram_endpoint(lambda: attacker, sock=sock)
    try:
        yield attacker
    finally:
        transport.close()


async def flood(attacker: Attacker, frames: Callable[[], list[Any]], rate_hz: float = 50.0) -> None:
    while True:
        for msg in frames():
            attacker.send(msg)
        await asyncio.sleep(1.0 / rate_hz)


async def when_tracking(vehicle: SimulatedRover) -> None:
    while not (vehicle.mode == MODE_GUIDED and vehicle.armed):  # noqa: ASYNC110 (the simulator has no event)
        await asyncio.sleep(0.05)
    await asyncio.sleep(1.0)


def run_with_attacker(attack: Callable[[Attacker, SimulatedRover], Any], *, signed: bool = False,
                      attacker_first: bool = False, **overrides: Any
                      ) -> tuple[RunSummary, Observer, SimulatedRover, Attacker]:
    port = free_udp_port()
    secret = secrets.token_bytes(32) if signed else None

    async def scenario() -> tuple[RunSummary, Observer, SimulatedRover, Attacker]:
        options = dataclasses.replace(vehicle_options(port), endpoint=f"udpout:127.0.0.1:{port}",
                                      signing_key=secret)
        config = daemon_config(port, mavlink={"endpoint": f"udpin:127.0.0.1:{port}"}, **overrides)
        observer = Observer()
        async with attacker_at(port) as attacker:
            daemon = asyncio.create_task(_daemon(config, secret, observer))
            attack_task: asyncio.Task[Any] | None = None
            if attacker_first:
                attack_task = asyncio.create_task(attack(attacker, None))  # type: ignore[arg-type]
                await asyncio.sleep(1.0)
            vehicle = SimulatedRover(options)
            async with vehicle:
                if attack_task is None:
                    attack_task = asyncio.create_task(attack(attacker, vehicle))
                summary = await daemon
                attack_task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await attack_task
        return summary, observer, vehicle, attacker

    return asyncio.run(asyncio.wait_for(scenario(), 120.0))


async def _daemon(config: Any, secret: bytes | None, observer: Observer) -> RunSummary:
    if secret is not None:
        import tempfile
        from pathlib import Path

        with tempfile.TemporaryDirectory() as folder:
            key_file = Path(folder) / "signing.key"
            key_file.write_text(secret.hex())
            key_file.chmod(0o600)
            config = config.model_copy(update={"mavlink": config.mavlink.model_copy(
                update={"signing_key_file": str(key_file)})})
            return await run_daemon(config, CONFIG_DIR, "test", "test config", observer=observer)
    return await run_daemon(config, CONFIG_DIR, "test", "test config", observer=observer)


def assert_drove_the_vehicles_mission(summary: RunSummary, vehicle: SimulatedRover) -> None:
    assert summary.exit_code == 0, summary
    assert summary.ended_by.startswith("path finished"), summary
    assert not any("took over" in cause or "reboot" in cause for cause in summary.failsafes), summary.failsafes
    x, y = MISSION_LOCAL[-1]
    assert math.hypot(vehicle.plant.pose.x_m - x, vehicle.plant.pose.y_m - y) < 0.3


# --- The four attacks, each failing ----------------------------------------------------------

def test_a_spoofed_heartbeat_in_hold_does_not_end_the_run() -> None:
    async def attack(attacker: Attacker, vehicle: SimulatedRover) -> None:
        await when_tracking(vehicle)
        attacker.send(attacker.heartbeat(MODE_HOLD))

    summary, _, vehicle, attacker = run_with_attacker(attack)
    assert_drove_the_vehicles_mission(summary, vehicle)
    assert attacker.received_datagrams == 0


def test_a_50_hz_flood_does_not_move_the_reply_address() -> None:
    async def attack(attacker: Attacker, vehicle: SimulatedRover) -> None:
        await when_tracking(vehicle)
        await flood(attacker, lambda: [attacker.heartbeat(MODE_GUIDED)])

    summary, observer, vehicle, attacker = run_with_attacker(attack)
    assert_drove_the_vehicles_mission(summary, vehicle)
    assert attacker.received_datagrams == 0, "the daemon replied to the attacker"
    # Every target the daemon sent reached the vehicle (loopback does not lose datagrams here).
    assert vehicle.received["SET_POSITION_TARGET_LOCAL_NED"] >= len(observer.steps)


def test_the_attackers_mission_is_not_taken() -> None:
    async def attack(attacker: Attacker, vehicle: SimulatedRover) -> None:
        await flood(attacker, attacker.mission)  # from the start: answers before anyone asks

    summary, _, vehicle, attacker = run_with_attacker(attack)
    assert_drove_the_vehicles_mission(summary, vehicle)
    assert attacker.received_datagrams == 0


def test_a_spoofed_local_position_is_not_the_pose_nor_a_reboot() -> None:
    async def attack(attacker: Attacker, vehicle: SimulatedRover) -> None:
        await when_tracking(vehicle)
        # Far away, and with a time_boot_ms that goes back: once it was a pose, then a "reboot".
        await flood(attacker, lambda: [attacker.local_position(5, 40.0, -40.0), attacker.attitude(5)])

    summary, observer, vehicle, _ = run_with_attacker(attack)
    assert_drove_the_vehicles_mission(summary, vehicle)
    assert all(math.hypot(step.pose.x_m - 40.0, step.pose.y_m + 40.0) > 30.0 for step in observer.steps)


# --- With signing: first to speak, and the same address, are not enough ---------------------

def test_with_signing_an_attacker_who_speaks_first_is_not_bound() -> None:
    async def attack(attacker: Attacker, vehicle: SimulatedRover | None) -> None:
        await flood(attacker, lambda: [attacker.heartbeat(MODE_GUIDED), *attacker.mission()])

    summary, _, vehicle, attacker = run_with_attacker(attack, signed=True, attacker_first=True)
    assert_drove_the_vehicles_mission(summary, vehicle)
    assert attacker.received_datagrams == 0


@contextlib.asynccontextmanager
async def signed_link_and_vehicle(secret: bytes, **link_options: Any
                                  ) -> AsyncIterator[tuple[MavlinkLink, Attacker, int]]:
    """A signed udpin link, and a 'vehicle' socket (an Attacker object holding the key) bound to a port
    of its own; yields the link, the vehicle and the vehicle's port."""
    link = MavlinkLink("udpin:127.0.0.1:0", 1, 191, 1, 1, heartbeat_period_s=0.05,
                       signing_key=SigningKey(secret), **link_options)
    async with link:
        task = asyncio.create_task(link.run())
        address = link.local_address()
        assert address is not None
        vehicle_port = free_udp_port()
        try:
            async with attacker_at(address[1], secret=secret, reuse_port_of=vehicle_port) as vehicle:
                yield link, vehicle, address[1]
        finally:
            await link.close()
            await task


def test_signed_link_refuses_unsigned_wrong_key_and_replayed_frames_from_the_vehicles_own_address() -> None:
    secret = secrets.token_bytes(32)

    async def main() -> None:
        async with signed_link_and_vehicle(secret) as (link, vehicle, port):
            heartbeats: list[int] = []
            positions: list[float] = []
            link.subscribe("HEARTBEAT", lambda msg, t: heartbeats.append(int(msg.custom_mode)))
            link.subscribe("LOCAL_POSITION_NED", lambda msg, t: positions.append(float(msg.x)))
            vehicle.send(vehicle.heartbeat(MODE_GUIDED))
            genuine = vehicle.local_position(1000, 1.0, 0.0)
            genuine_bytes = genuine.pack(vehicle.mav)
            assert vehicle.transport is not None
            vehicle.transport.sendto(genuine_bytes)
            await asyncio.sleep(0.2)
            assert heartbeats == [MODE_GUIDED] and positions == [1.0]
            assert link.peer_address is not None and link.peer_address[1] == vehicle_port_of(vehicle)
            # Same source address and port as the vehicle (SO_REUSEPORT): only the signature tells.
            async with attacker_at(port, reuse_port_of=vehicle_port_of(vehicle)) as unsigned, \
                    attacker_at(port, secret=secrets.token_bytes(32),
                                reuse_port_of=vehicle_port_of(vehicle)) as wrong_key:
                unsigned.send(unsigned.heartbeat(MODE_HOLD))
                wrong_key.send(wrong_key.heartbeat(MODE_HOLD))
                assert unsigned.transport is not None
                unsigned.transport.sendto(genuine_bytes)  # an exact replay
                await asyncio.sleep(0.2)
            assert heartbeats == [MODE_GUIDED] and positions == [1.0]
            counters = link.counters()
            assert (counters["rx_unsigned"], counters["rx_bad_signature"], counters["rx_replayed"]) == (1, 1, 1)
            # The vehicle's next frames still count.
            vehicle.send(vehicle.heartbeat(MODE_GUIDED))
            await asyncio.sleep(0.2)
            assert heartbeats == [MODE_GUIDED, MODE_GUIDED]

    asyncio.run(asyncio.wait_for(main(), 30.0))


def vehicle_port_of(vehicle: Attacker) -> int:
    assert vehicle.transport is not None
    return int(vehicle.transport.get_extra_info("sockname")[1])


def test_a_badly_signed_frame_with_a_future_timestamp_does_not_lock_the_vehicle_out() -> None:
    """pymavlink's own check stores the timestamp before it checks the signature; ours does not."""
    secret = secrets.token_bytes(32)

    async def main() -> None:
        async with signed_link_and_vehicle(secret) as (link, vehicle, port):
            heard: list[float] = []
            link.subscribe("HEARTBEAT", lambda msg, t: heard.append(t))
            async with attacker_at(port, secret=secrets.token_bytes(32),
                                   reuse_port_of=vehicle_port_of(vehicle)) as forger:
                forger.mav.signing.timestamp = timestamp_now() + 10**12  # far ahead, same link id and system
                forger.send(forger.heartbeat(MODE_HOLD))
                await asyncio.sleep(0.1)
            vehicle.send(vehicle.heartbeat(MODE_GUIDED))
            await asyncio.sleep(0.2)
            assert len(heard) == 1
            assert link.counters()["rx_bad_signature"] == 1

    asyncio.run(asyncio.wait_for(main(), 30.0))


# --- Changing address: only with the key, only after silence ---------------------------------

@pytest.mark.parametrize("signed", [False, True])
def test_a_new_address_is_taken_only_when_signed_and_the_old_one_is_silent(signed: bool) -> None:
    secret = secrets.token_bytes(32)

    async def main() -> None:
        link = MavlinkLink("udpin:127.0.0.1:0", 1, 191, 1, 1, heartbeat_period_s=0.05,
                           signing_key=SigningKey(secret) if signed else None, rebind_after_silence_s=2.0)
        async with link:
            task = asyncio.create_task(link.run())
            address = link.local_address()
            assert address is not None
            try:
                async with attacker_at(address[1], secret=secret if signed else None) as old:
                    old.send(old.heartbeat(MODE_GUIDED))
                    await asyncio.sleep(0.1)
                    first = link.peer_address
                    assert first is not None and first[1] == vehicle_port_of(old)
                    async with attacker_at(address[1]) as unsigned_new, \
                            attacker_at(address[1], secret=secret if signed else None) as moved:
                        moved.mav.signing.link_id = 2  # a stream of its own: the old one's timestamps stay valid
                        # Volume from a new address while the old one still talks: no move.
                        for _ in range(100):
                            unsigned_new.send(unsigned_new.heartbeat(MODE_HOLD))
                        moved.send(moved.heartbeat(MODE_GUIDED))
                        old.send(old.heartbeat(MODE_GUIDED))
                        await asyncio.sleep(0.1)
                        assert link.peer_address == first
                        # The old address falls silent; volume without the key still moves nothing.
                        await asyncio.sleep(2.2)
                        for _ in range(100):
                            unsigned_new.send(unsigned_new.heartbeat(MODE_HOLD))
                        await asyncio.sleep(0.1)
                        assert link.peer_address == first
                        moved.send(moved.heartbeat(MODE_GUIDED))
                        await asyncio.sleep(0.1)
                        expected = vehicle_port_of(moved) if signed else first[1]
                        assert link.peer_address is not None and link.peer_address[1] == expected
                        assert unsigned_new.received_datagrams == 0
            finally:
                await link.close()
                await task

    asyncio.run(asyncio.wait_for(main(), 30.0))
