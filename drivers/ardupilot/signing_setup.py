"""Putting a MAVLink 2 signing key on an ArduPilot autopilot with SETUP_SIGNING, and checking it took.

ArduPilot stores the key and a timestamp when it gets SETUP_SIGNING while disarmed (armed, it answers
``STATUSTEXT "ERROR: Won't setup signing when armed"``); there is no ack. From then on it signs
every frame on every link, and on every link but its trusted channel 0 (USB, SITL's serial0) it drops
unsigned, wrongly signed and replayed frames without a word. So the only proof that the key took is a
HEARTBEAT from the vehicle correctly signed with it: :func:`setup_signing` waits for one on a new link
that signs with the new key.

A vehicle that already signs with another key only listens to frames signed with that one: give it as
``current_key``. A zero key with timestamp 0 turns signing off (:func:`disable_signing`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator

from drivers.ardupilot.monitor import AutopilotMonitor
from drivers.interfaces import DriverOperationError, DriverTimeoutError
from drivers.mavlink import MavlinkLink
from drivers.mavlink.signing import SigningKey, timestamp_now

log = logging.getLogger(__name__)

_SENDS = 3
_SEND_INTERVAL_S = 0.3


@contextlib.asynccontextmanager
async def _running(link: MavlinkLink) -> AsyncIterator[MavlinkLink]:
    async with link:
        task = asyncio.get_running_loop().create_task(link.run(), name="setup-signing link")
        try:
            yield link
        finally:
            await link.close()
            with contextlib.suppress(asyncio.CancelledError):
                await task


def _explain_silence(link: MavlinkLink, what: str, timeout_s: float) -> str:
    counters = link.counters()
    hints = []
    if counters.get("rx_bad_signature"):
        hints.append(f"{counters['rx_bad_signature']} frames signed with another key (give the key it has now)")
    if counters.get("rx_unsigned"):
        hints.append(f"{counters['rx_unsigned']} unsigned frames (it does not sign)")
    if counters.get("rx_replayed") or counters.get("rx_stale_new_stream"):
        hints.append("frames with old signing timestamps")
    if not counters.get("rx_messages"):
        hints.append("nothing at all received")
    return (f"no {what} from system {link.target_system} on {link.endpoint} within {timeout_s:g} s"
            + (f": {'; '.join(hints)}" if hints else ""))


async def _heartbeat(link: MavlinkLink, timeout_s: float, what: str) -> AutopilotMonitor:
    monitor = AutopilotMonitor(link, log_statustext=True)
    try:
        async with asyncio.timeout(timeout_s):
            await monitor.wait_for(lambda: monitor.heartbeat_monotonic_s is not None)
    except TimeoutError:
        raise DriverTimeoutError(_explain_silence(link, what, timeout_s)) from None
    return monitor


def _link(endpoint: str, source_system: int, source_component: int, target_system: int, target_component: int,
          key: SigningKey | None, link_id: int) -> MavlinkLink:
    return MavlinkLink(endpoint, source_system, source_component, target_system, target_component,
                       signing_key=key, signing_link_id=link_id)


async def _send_setup(link: MavlinkLink, secret: bytes, initial_timestamp: int) -> None:
    for _ in range(_SENDS):
        link.send(link.mav.setup_signing_encode(link.target_system, link.target_component or 1, list(secret),
                                                initial_timestamp))
        await asyncio.sleep(_SEND_INTERVAL_S)


async def setup_signing(
    endpoint: str, key: SigningKey, *, current_key: SigningKey | None = None, source_system: int = 255,
    source_component: int = 190, target_system: int = 1, target_component: int = 1, link_id: int = 1,
    timeout_s: float = 5.0,
) -> str:
    """Store ``key`` on the autopilot and prove it by a HEARTBEAT signed with it; return what was done.

    Raises :class:`DriverOperationError` when the vehicle is armed or the key did not take, and
    :class:`DriverTimeoutError` when the vehicle cannot be heard (with why, from the link's counters).
    """
    async with _running(_link(endpoint, source_system, source_component, target_system, target_component,
                              current_key, link_id)) as link:
        monitor = await _heartbeat(link, timeout_s, "HEARTBEAT" + (" signed with the current key" if current_key
                                                                  else ""))
        if monitor.armed:
            raise DriverOperationError(f"system {target_system} is armed: ArduPilot refuses SETUP_SIGNING when "
                                       "armed; disarm it first")
        # Never behind what the vehicle has signed with (its timestamp runs ahead of the clock after reboots).
        initial_timestamp = max(timestamp_now(), link.signing_timestamp() or 0)
        await _send_setup(link, key.secret, initial_timestamp)
        refused = monitor.last_text("ERROR: Won't setup signing")
        if refused:
            raise DriverOperationError(f"system {target_system} refused SETUP_SIGNING: {refused!r}")
    async with _running(_link(endpoint, source_system, source_component, target_system, target_component,
                              key, link_id)) as link:
        try:
            await _heartbeat(link, timeout_s, f"HEARTBEAT signed with {key}")
        except DriverTimeoutError as exc:
            raise DriverOperationError(f"the key did not take: {exc}") from None
    log.info("signing set up on system %d with %s", target_system, key)
    return f"system {target_system} on {endpoint} now signs with {key} (it stores the key: it survives reboots)"


async def disable_signing(
    endpoint: str, current_key: SigningKey, *, source_system: int = 255, source_component: int = 190,
    target_system: int = 1, target_component: int = 1, link_id: int = 1, timeout_s: float = 5.0,
) -> str:
    """Turn signing off on the autopilot (a zero key, timestamp 0), and check that it still answers an
    unsigned link."""
    async with _running(_link(endpoint, source_system, source_component, target_system, target_component,
                              current_key, link_id)) as link:
        monitor = await _heartbeat(link, timeout_s, f"HEARTBEAT signed with {current_key}")
        if monitor.armed:
            raise DriverOperationError(f"system {target_system} is armed: disarm it first")
        await _send_setup(link, bytes(32), 0)
    async with _running(_link(endpoint, source_system, source_component, target_system, target_component,
                              None, link_id)) as link:
        await _heartbeat(link, timeout_s, "HEARTBEAT (unsigned)")
    return f"system {target_system} on {endpoint} no longer signs"


__all__ = ["disable_signing", "setup_signing"]
