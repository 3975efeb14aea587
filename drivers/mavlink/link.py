"""One MAVLink connection to one vehicle: our heartbeat, command_long with retries, routing.

pymavlink is used as the codec only: messages are built with the
``ardupilotmega`` dialect's ``*_encode`` methods and ``pack()``, and every
frame found in the byte stream is decoded with ``MAVLink.decode()``. No
``mavutil`` blocking read runs anywhere.

Everything received is counted; nothing malformed raises. Messages from
systems or components other than the target, and messages addressed to
someone else, are counted and never reach a subscriber.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import deque
from collections.abc import Awaitable, Callable, Iterable, Mapping, Sequence
from types import TracebackType
from typing import Any, Self

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drivers.interfaces import DriverInitError, DriverTimeoutError, Fault, Link, RawTap
from drivers.mavlink.endpoints import parse_endpoint
from drivers.mavlink.framing import MavlinkFramer
from drivers.mavlink.names import TOPIC_RX, TOPIC_TX, MavMessage, MessageCallback, command_name
from drivers.mavlink.packing import FramePacker
from drivers.mavlink.signing import Signer, SigningKey
from drivers.mavlink.transports import (
    DEFAULT_MAX_TX_BUFFER_BYTES,
    Counters,
    SerialTransport,
    TcpTransport,
    Transport,
    UdpTransport,
)

log = logging.getLogger(__name__)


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
    "rx_unsigned", "rx_bad_signature", "rx_replayed", "rx_stale_new_stream",
    "rx_other_address", "rx_other_address_bytes", "rx_before_bound", "peer_binds",
)

#: Foreign UDP addresses logged by name at most this many (a spoofer can use many).
_MAX_FOREIGN_ADDRESSES_LOGGED = 16


class MavlinkLink(Link):
    """One MAVLink connection to one vehicle (``target_system``/``target_component``).

    ``async with link:`` opens the endpoint; ``await link.run()`` sends our
    HEARTBEAT every ``heartbeat_period_s`` as an onboard controller, keeps the
    transport alive, and runs the services the roles registered with
    :meth:`add_service`. ``target_component`` 0 accepts every component of
    the target system.

    Signing (``signing_key``): every frame we send is signed with link id ``signing_link_id``, and
    every frame received must be correctly signed and new (:mod:`drivers.mavlink.signing`); the
    others are counted (``rx_unsigned``, ``rx_bad_signature``, ``rx_replayed``,
    ``rx_stale_new_stream``) and never reach a subscriber.

    One vehicle, one address (``udpin``): the link binds to ``peer_address`` when given, else to the
    address the target's first valid autopilot HEARTBEAT came from (signed, when signing is on).
    Until then nothing goes out and nothing reaches a subscriber (``rx_before_bound``); after it,
    datagrams from any other address are counted (``rx_other_address``) and dropped unread, whatever
    system id they claim. A learned binding moves to a new address only when signing is on, the bound
    address has been silent for ``rebind_after_silence_s``, and the new address sends a correctly
    signed, new autopilot HEARTBEAT: sending more does not help anyone without the key. Without
    signing a learned address holds for the life of the link (restart the daemon, or configure
    ``peer_address``, to change it).

    :meth:`fault` names a lost link: a TCP or serial connection down, or nothing valid from the
    target for ``link_lost_s``.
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
        signing_key: SigningKey | None = None,
        signing_link_id: int = 1,
        peer_address: tuple[str, int] | None = None,
        rebind_after_silence_s: float = 5.0,
        link_lost_s: float = 1.0,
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
        if not link_lost_s > 0.0:
            raise ValueError(f"MavlinkLink: link_lost_s must be > 0, got {link_lost_s!r}")
        if peer_address is not None and self.endpoint.kind != "udpin":
            raise ValueError(f"MavlinkLink: peer_address is for udpin endpoints, not {self.endpoint}")
        self._link_lost_s = link_lost_s
        self._rebind_after_silence_s = rebind_after_silence_s
        # Two pymavlink objects: the encoder signs what it packs; the decoder has no key, so that
        # signatures are checked by our Signer (see drivers.mavlink.signing for why).
        self._mav = mavlink.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self._decoder = mavlink.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self._decoder.robust_parsing = True
        self._framer = MavlinkFramer(self._decoder)
        self._signer = Signer(signing_key, self._mav, signing_link_id) if signing_key is not None else None
        self._binds = self.endpoint.kind == "udpin"
        self._peer_fixed = peer_address is not None
        self._peer: tuple[str, int] | None = peer_address
        self._peer_heard_s: float | None = None
        self._foreign_addresses: set[Any] = set()
        self._rejections_logged: set[str] = set()
        self._last_valid_rx_s: float | None = None
        self._counters = Counters(_COUNTER_NAMES)
        self._subscribers: dict[str, list[MessageCallback]] = {}
        self._services: list[tuple[str, Callable[[], Awaitable[None]]]] = []
        self._service_tasks: list[asyncio.Task[None]] = []
        self._task_group: asyncio.TaskGroup | None = None
        self._transport: Transport | None = None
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
        transport: Transport
        if self.endpoint.kind in ("udpin", "udpout"):
            transport = UdpTransport(self, self.endpoint, self._max_tx_buffer_bytes)
        elif self.endpoint.kind == "tcp":
            transport = TcpTransport(self, self.endpoint, self._max_tx_buffer_bytes)
        else:
            transport = SerialTransport(self, self.endpoint, self._max_tx_buffer_bytes)
        await transport.open()
        self._transport = transport
        if self._peer is not None:
            transport.set_peer(self._peer)
        log.info("MAVLink %s open: we are %d/%d, following system %d component %s; %s; %s",
                 self.endpoint, self.source_system, self.source_component, self.target_system,
                 self.target_component or "any",
                 f"signing with {self._signer.key} as link {self._signer.link_id}" if self._signer else "unsigned",
                 (f"bound to {_address(self._peer)}" if self._peer_fixed else "binding to the vehicle's first "
                  "valid heartbeat") if self._binds else "one peer by connection")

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

    def signing_timestamp(self) -> int | None:
        """Our signing timestamp now (10 µs units since 2015), None when not signing."""
        return self._signer.timestamp if self._signer is not None else None

    @property
    def signing(self) -> bool:
        return self._signer is not None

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
        if not self._may_send():
            return False
        seq = self._mav.seq
        try:
            data = msg.pack(self._mav)
        except Exception as exc:  # struct.error for a field out of range, TypeError for a wrong type
            return self._encode_failed(msg.get_type(), exc)
        if not self._write_frame(seq, data):
            return False
        if self._tap is not None:
            self._emit_tap(TOPIC_TX, msg, time.monotonic(), self.source_system, self.source_component)
        return True

    def send_values(self, packer: FramePacker, values: Sequence[Any]) -> bool:
        """:meth:`send` of a message given as its field values (``packer``'s message type, the values
        in pymavlink's field order): the same frame, counters and tap record, without a pymavlink
        message object in between (see :mod:`drivers.mavlink.packing`). Never blocks."""
        if not self._may_send():
            return False
        seq = self._mav.seq
        try:
            data = packer.pack(self._mav, values)
        except Exception as exc:  # struct.error, OverflowError: a value its field cannot hold
            return self._encode_failed(packer.msg_type, exc)
        if not self._write_frame(seq, data):
            return False
        if self._tap is not None:
            self._tap_record(TOPIC_TX, time.monotonic(), packer.msg_type, packer.msg_id, self.source_system,
                             self.source_component, seq, lambda: scalar_tap_fields(packer.field_names, values))
        return True

    def _may_send(self) -> bool:
        """The link is open (else the frame is counted dropped); signing has its timestamp ready."""
        if self._transport is None or self._is_closed:
            self._counters.add("tx_dropped")
            return False
        if self._signer is not None:
            self._signer.before_send()
        return True

    def _encode_failed(self, msg_type: str, exc: Exception) -> bool:
        self._counters.add("tx_encode_errors")
        log.warning("MAVLink: cannot encode %s: %s", msg_type, exc)
        return False

    def _write_frame(self, seq: int, data: bytes) -> bool:
        """Queue a frame packed with sequence number ``seq``, and count it: sent, or dropped."""
        assert self._transport is not None
        self._mav.seq = (seq + 1) % 256
        if not self._transport.write(data):
            self._counters.add("tx_dropped")
            return False
        self._counters.add("tx_messages")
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
        if self._binds and self._peer is not None and address != self._peer and not self._may_rebind(now):
            # Not the vehicle: not even decoded.
            self._counters.add("rx_other_address")
            self._counters.add("rx_other_address_bytes", len(data))
            self._note_foreign_address(address)
            return
        for msg in self._framer.feed(data, end_of_datagram=True):
            self._dispatch(msg, now, address)

    def _on_stream_data(self, data: bytes) -> None:
        now = time.monotonic()
        self._counters.add("rx_bytes", len(data))
        for msg in self._framer.feed(data):
            self._dispatch(msg, now, None)

    def _dispatch(self, msg: MavMessage, now: float, address: Any) -> None:
        msg_type: str = msg.get_type()
        self._counters.add("rx_messages")
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        if self._tap is not None:
            self._emit_tap(TOPIC_RX, msg, now, sysid, compid)
        if self._signer is not None:
            rejection = self._signer.check(msg.get_msgbuf())
            if rejection is not None:
                self._counters.add(f"rx_{rejection}")
                self._note_rejection(rejection, sysid, compid, msg_type, address)
                return
        if sysid != self.target_system:
            self._counters.add("rx_other_system")
            self._note_foreign(sysid, compid, msg_type)
            return
        if self.target_component and compid != self.target_component:
            self._counters.add("rx_other_component")
            self._note_foreign(sysid, compid, msg_type)
            return
        if self._binds and address != self._peer and not self._bind(msg, address, now):
            return
        if not self._addressed_to_us(msg):
            self._counters.add("rx_not_for_us")
            return
        self._last_valid_rx_s = now
        if self._binds:
            self._peer_heard_s = now
        for callback in tuple(self._subscribers.get(msg_type, ())):
            try:
                callback(msg, now)
            except Exception:
                self._counters.add("callback_errors")
                if msg_type not in self._callback_errors_logged:
                    self._callback_errors_logged.add(msg_type)
                    log.exception("MAVLink: a %s subscriber failed (logged once; counted after)", msg_type)

    # -- One vehicle, one address (udpin)

    @property
    def peer_address(self) -> tuple[str, int] | None:
        """The address we reply to and take traffic from (``udpin``), None before binding."""
        return self._peer

    def _may_rebind(self, now: float) -> bool:
        """A learned binding may move only with signing on and the bound address silent long enough."""
        if self._peer_fixed or self._signer is None:
            return False
        heard = self._peer_heard_s
        return heard is None or now - heard >= self._rebind_after_silence_s

    def _bind(self, msg: MavMessage, address: Any, now: float) -> bool:
        """Take ``address`` as the vehicle's if ``msg`` (from the target, signed when signing is on)
        is its autopilot's HEARTBEAT; else count it and say no."""
        is_autopilot_heartbeat = (msg.get_type() == "HEARTBEAT"
                                  and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID)
        if self._peer is None:
            if not is_autopilot_heartbeat:
                self._counters.add("rx_before_bound")
                return False
            log.info("MAVLink %s: bound to %s (the first%s autopilot HEARTBEAT of system %d); traffic from "
                     "any other address is dropped", self.endpoint, _address(address),
                     " signed" if self._signer else "", self.target_system)
        else:
            if not (is_autopilot_heartbeat and self._may_rebind(now)):
                self._counters.add("rx_other_address")
                self._note_foreign_address(address)
                return False
            silent_s = now - self._peer_heard_s if self._peer_heard_s is not None else math.inf
            log.warning("MAVLink %s: the vehicle moved from %s to %s (a signed HEARTBEAT after %.1f s of "
                        "silence from the old address); bound to the new one", self.endpoint,
                        _address(self._peer), _address(address), silent_s)
        self._peer = (str(address[0]), int(address[1]))
        self._counters.add("peer_binds")
        if self._transport is not None:
            self._transport.set_peer(self._peer)
        return True

    def _note_foreign_address(self, address: Any) -> None:
        if address in self._foreign_addresses or len(self._foreign_addresses) >= _MAX_FOREIGN_ADDRESSES_LOGGED:
            return
        self._foreign_addresses.add(address)
        log.warning("MAVLink %s: dropping traffic from %s: bound to the vehicle at %s (counted in "
                    "rx_other_address)", self.endpoint, _address(address), _address(self._peer))

    def _note_rejection(self, rejection: str, sysid: int, compid: int, msg_type: str, address: Any) -> None:
        if rejection in self._rejections_logged:
            return
        self._rejections_logged.add(rejection)
        where = f" from {_address(address)}" if address is not None else ""
        log.warning("MAVLink %s: refused a %s frame (%s) claiming system %d component %d%s; logged once, "
                    "counted in rx_%s", self.endpoint, rejection.replace("_", " "), msg_type, sysid, compid,
                    where, rejection)

    # -- Liveness

    def fault(self) -> Fault | None:
        """A lost link, named with its endpoint and for how long; None while it is up (or before the
        vehicle was first heard: start-up waits for it)."""
        now = time.monotonic()
        transport = self._transport
        if transport is not None and transport.down_since_s is not None and self._last_valid_rx_s is not None:
            return Fault(f"MAVLink link lost: {self.endpoint} down for {now - transport.down_since_s:.2f} s "
                         f"({transport.down_why})")
        if self._last_valid_rx_s is None:
            return None
        silent_s = now - self._last_valid_rx_s
        if silent_s <= self._link_lost_s:
            return None
        peer = f" from {_address(self._peer)}" if self._peer is not None else ""
        refused = self._refused_total()
        return Fault(f"MAVLink link lost: nothing valid from system {self.target_system}{peer} on {self.endpoint} "
                     f"for {silent_s:.2f} s (limit {self._link_lost_s:g} s)"
                     + (f"; {refused} frames refused so far (signature or address)" if refused else ""))

    def _refused_total(self) -> int:
        values = self._counters.snapshot()
        return sum(values.get(name, 0) for name in ("rx_unsigned", "rx_bad_signature", "rx_replayed",
                                                     "rx_stale_new_stream", "rx_other_address"))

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
        self._tap_record(topic, t, msg.get_type(), msg.get_msgId(), sysid, compid, msg.get_seq(),
                         lambda: tap_fields(msg))

    def _tap_record(self, topic: str, t: float, msg_type: str, msg_id: int, sysid: int, compid: int, seq: int,
                    fields: Callable[[], dict[str, Any]]) -> None:
        """The raw tap's record of a message; a failure to make or take it is counted, never raised."""
        assert self._tap is not None
        try:
            self._tap(topic, {"t_monotonic_s": t, "msg_type": msg_type, "msg_id": msg_id, "sysid": sysid,
                              "compid": compid, "seq": seq, "fields": fields()})
        except Exception:
            self._counters.add("tap_errors")
            log.debug("MAVLink tap failed", exc_info=True)


def _address(address: Any) -> str:
    return f"{address[0]}:{address[1]}" if address is not None else "-"


def tap_fields(msg: MavMessage) -> dict[str, Any]:
    """A message's fields for the raw tap: ``msg.to_dict()`` without its ``mavpackettype``, made
    JSON-safe (:func:`_json_safe`), the signing key of a SETUP_SIGNING never recorded. The same dict,
    built without ``to_dict``'s call per field for the numbers that make up nearly every field: a
    few hundred messages a second pass here."""
    names = msg._fieldnames
    fields = scalar_tap_fields(names, [getattr(msg, name) for name in names],
                               lambda name, _value: msg.format_attr(name))  # text, arrays: as to_dict gives them
    if "secret_key" in fields:  # SETUP_SIGNING: the key is never recorded
        fields["secret_key"] = "<not recorded>"
    return fields


def scalar_tap_fields(names: Sequence[str], values: Sequence[Any],
                      formatted: Callable[[str, Any], Any] | None = None) -> dict[str, Any]:
    """The tap's fields of a message by its field names and values: an int as it is, a float as it
    is but NaN and infinities as None (not JSON); any other value as ``formatted(name, value)``
    gives it (default: the value itself), made JSON-safe (:func:`_json_safe`)."""
    fields: dict[str, Any] = {}
    isfinite = math.isfinite
    for name, value in zip(names, values, strict=True):
        kind = type(value)
        if kind is float:
            fields[name] = value if isfinite(value) else None
        elif kind is int:
            fields[name] = value
        else:
            fields[name] = _json_safe(value if formatted is None else formatted(name, value))
    return fields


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
