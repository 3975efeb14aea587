"""The CAN link to two ODrive axes: the bus, its receive path, the axes' last word, the counters.

One :class:`OdriveCanLink` owns the bus and the state of the two axes (left and
right wheel); :class:`OdriveWheels` (an :class:`~drivers.interfaces.Actuator`)
and :class:`WheelOdometry` (a :class:`~drivers.interfaces.PoseSource`) are
roles on top of it.

The wire protocol: the 11-bit arbitration id is ``node_id << 5 | cmd_id``; the
payloads are described by the project's DBC file (``config/odrive_cansimple.dbc``,
frame ids of node 0), and every frame is encoded and decoded as it says: through a
``struct`` layout compiled from it at open where the message allows, through
cantools otherwise (:mod:`drivers.odrive.codec`).

Behaviour of a real axis that this driver relies on:

- it obeys ``Set_Input_Vel`` only in ``CLOSED_LOOP_CONTROL``;
- its velocity watchdog (``axis.config.watchdog_timeout``) drops it to IDLE
  with ``WATCHDOG_TIMER_EXPIRED`` when commands stop;
- its cyclic heartbeat carries the axis state and the active error bits;
- an axis in error needs ``Clear_Errors`` and a new state request.

Times: every frame carries its own receive timestamp (``msg.timestamp``, wall
clock for socketcan and virtual); it is converted to the monotonic clock with
an offset measured at open (and re-measured every few seconds, or when a frame
time looks implausible, so that an NTP step or slew does not shift liveness).
Odometry and liveness use these frame times, not the time of processing.

Link truth: a send that fails for another reason than a full buffer, a receive
error (SocketCAN reports ``ENETDOWN`` when the interface goes down), or an
interface whose ``operstate`` says ``down`` marks the link down, with the wall
time it went down (:attr:`OdriveCanLink.down`); it is up again only once a send
succeeds and a frame is received. The receive lag, from a frame's kernel
timestamp to its handling here, is measured for every frame (``lag_s`` on the
``/can/rx`` tap), averaged per half second (:attr:`OdriveCanLink.receive_lag_s`),
and its largest value counted in ``rx_lag_max_ms``.
"""


from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from drivers.interfaces import DriverInitError, DriverOperationError, Link, RawTap
from drivers.odrive.codec import CanSimpleCodec, FrameError
from drivers.odrive.protocol import (
    AXIS_TO_HOST,
    CAN_ERR_BUSOFF,
    CAN_ERR_RESTARTED,
    CMD_GET_ENCODER_ESTIMATES,
    CMD_GET_ERROR,
    CMD_HEARTBEAT,
    CMD_ID_BITS,
    CMD_ID_MASK,
    HOST_TO_AXIS,
    KERNEL_FILTER_INTERFACES,
    NODE_ID_MAX,
    AxisState,
    arbitration_id,
    describe_error_frame,
)

logger = logging.getLogger(__name__)

#: The link's counters (``counters()``), in the order they are logged.
COUNTER_NAMES: tuple[str, ...] = (
    "rx",
    "tx",
    "tx_full",
    "tx_error",
    "encode_error",
    "unknown_id",
    "malformed",
    "nonfinite",
    "remote_frames",
    "foreign_commands",
    "error_frames",
    "bus_off",
    "rx_errors",
    "dispatch_errors",
    "timestamp_resync",
    "tap_errors",
    "heartbeats",
    "encoder_estimates",
    "nonfinite_commands",
    "commands_while_disarmed",
    "odometry_jumps",
    "odometry_rebaselines",
    "odometry_lost",
    "link_down",
    "rx_lag_max_ms",
)

#: Frames handled per receive callback at most, so that a flood cannot hold the event loop.
RX_BATCH = 64
#: The receive lag is averaged over windows this long.
RECEIVE_LAG_WINDOW_S = 0.5
#: Consecutive failed sends (other than a full buffer) that mark the link down.
TX_FAILURES_DOWN = 3
#: ``/sys/class/net/<channel>/operstate`` is read at most this often (socketcan only).
OPERSTATE_INTERVAL_S = 0.2


@dataclass(frozen=True, slots=True)
class AxisConfig:
    """One wheel's ODrive axis.

    ``direction`` is the sign (+1 or -1) that makes positive motor turns/s drive
    the rover forward on that wheel (mirrored motors have opposite signs).
    """

    node_id: int
    direction: int

    def __post_init__(self) -> None:
        if not 0 <= self.node_id <= NODE_ID_MAX:
            raise ValueError(f"AxisConfig.node_id must be 0..{NODE_ID_MAX}, got {self.node_id}")
        if self.direction not in (1, -1):
            raise ValueError(f"AxisConfig.direction must be +1 or -1, got {self.direction}")


@dataclass(frozen=True, slots=True)
class AxisSnapshot:
    """What the link knows of one axis, at the time of the call."""

    side: str
    node_id: int
    #: Monotonic time of the newest heartbeat (its frame's receive time), None if never heard.
    heartbeat_monotonic_s: float | None
    heartbeat_count: int
    axis_error: int
    axis_state: int
    procedure_result: int
    #: From the newest Get_Error answer (asked for when an error appears).
    active_errors: int | None
    disarm_reason: int | None
    #: From the newest encoder estimate, converted to the wheel, forward positive.
    wheel_pos_rad: float | None
    wheel_vel_radps: float | None
    estimate_monotonic_s: float | None


@dataclass(slots=True)
class _AxisRecord:
    side: str
    config: AxisConfig
    heartbeat_monotonic_s: float | None = None
    heartbeat_count: int = 0
    axis_error: int = 0
    axis_state: int = int(AxisState.UNDEFINED)
    procedure_result: int = 0
    active_errors: int | None = None
    disarm_reason: int | None = None
    wheel_pos_rad: float | None = None
    wheel_vel_radps: float | None = None
    estimate_monotonic_s: float | None = None
    #: The snapshot of the record as it is now; any change of a field drops it (``__setattr__``). The
    #: control loop asks for a snapshot some ten times a cycle (faults, feedback, the failsafes) and
    #: the record changes a few hundred times a second: made once per change, not once per question.
    _snapshot: AxisSnapshot | None = field(default=None, repr=False, compare=False)

    def __setattr__(self, name: str, value: Any) -> None:
        object.__setattr__(self, name, value)
        if name != "_snapshot":
            object.__setattr__(self, "_snapshot", None)

    def set_estimate(self, wheel_pos_rad: float, wheel_vel_radps: float, estimate_monotonic_s: float) -> None:
        """The three fields of an encoder estimate at once (one snapshot dropped, not three)."""
        object.__setattr__(self, "wheel_pos_rad", wheel_pos_rad)
        object.__setattr__(self, "wheel_vel_radps", wheel_vel_radps)
        object.__setattr__(self, "estimate_monotonic_s", estimate_monotonic_s)
        object.__setattr__(self, "_snapshot", None)

    def snapshot(self) -> AxisSnapshot:
        snapshot = self._snapshot
        if snapshot is None:
            snapshot = self._snapshot = self._make_snapshot()
        return snapshot

    def _make_snapshot(self) -> AxisSnapshot:
        return AxisSnapshot(
            side=self.side,
            node_id=self.config.node_id,
            heartbeat_monotonic_s=self.heartbeat_monotonic_s,
            heartbeat_count=self.heartbeat_count,
            axis_error=self.axis_error,
            axis_state=self.axis_state,
            procedure_result=self.procedure_result,
            active_errors=self.active_errors,
            disarm_reason=self.disarm_reason,
            wheel_pos_rad=self.wheel_pos_rad,
            wheel_vel_radps=self.wheel_vel_radps,
            estimate_monotonic_s=self.estimate_monotonic_s,
        )


#: ``listener(side, wheel_pos_rad, wheel_vel_radps, measured_monotonic_s)``
EstimateListener = Callable[[str, float, float, float], None]


class RateLimitedLog:
    """Logs a kind of event at most once per interval, saying how many were suppressed."""

    def __init__(self, interval_s: float = 5.0) -> None:
        self._interval_s = interval_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def log(self, key: str, level: int, message: str, *args: object, exc_info: bool = False) -> None:
        now = time.monotonic()
        last = self._last.get(key)
        if last is not None and now - last < self._interval_s:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return
        suppressed = self._suppressed.pop(key, 0)
        self._last[key] = now
        if suppressed:
            message += " (%d similar suppressed)"
            args = (*args, suppressed)
        logger.log(level, message, *args, exc_info=exc_info)


def _is_buffer_full(exc: can.CanError) -> bool:
    code = getattr(exc, "error_code", None)
    return code in (None, errno.ENOBUFS, errno.EAGAIN)


def _json_safe(value: float) -> float | None:
    return value if math.isfinite(value) else None


class OdriveCanLink(Link):
    """The CAN bus to the two wheel axes, and what they last said.

    ``interface``/``channel``/``bitrate`` go to :func:`can.Bus` (``bitrate`` is
    ignored by socketcan, where ``ip link`` sets it). ``gear_ratio`` is motor
    turns per wheel turn. An axis is alive while its heartbeats are less than
    ``heartbeat_timeout_s`` old.
    """

    name = "odrive_can"

    def __init__(
        self,
        *,
        interface: str,
        channel: str,
        bitrate: int | None,
        dbc_path: Path,
        left: AxisConfig,
        right: AxisConfig,
        gear_ratio: float,
        heartbeat_timeout_s: float,
        tap: RawTap | None = None,
    ) -> None:
        if left.node_id == right.node_id:
            raise ValueError(f"left and right axes share node id {left.node_id}")
        if not (math.isfinite(gear_ratio) and gear_ratio > 0.0):
            raise ValueError(f"gear_ratio must be a positive number, got {gear_ratio!r}")
        if not (math.isfinite(heartbeat_timeout_s) and heartbeat_timeout_s > 0.0):
            raise ValueError(f"heartbeat_timeout_s must be > 0, got {heartbeat_timeout_s!r}")
        self.interface = interface
        self.channel = channel
        self.bitrate = bitrate
        self.dbc_path = Path(dbc_path)
        self.gear_ratio = gear_ratio
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self._tap = tap
        self._axes: dict[str, _AxisRecord] = {
            "left": _AxisRecord("left", left),
            "right": _AxisRecord("right", right),
        }
        self._by_node: dict[int, _AxisRecord] = {a.config.node_id: a for a in self._axes.values()}
        self._codec: CanSimpleCodec | None = None
        self._bus: can.BusABC | None = None
        #: For interfaces without a file descriptor (virtual, most USB adapters): the receive thread.
        self._rx_thread: threading.Thread | None = None
        self._rx_stop = threading.Event()
        self._closed: asyncio.Event | None = None
        self._counters: dict[str, int] = dict.fromkeys(COUNTER_NAMES, 0)
        self._estimate_listeners: list[EstimateListener] = []
        self._waiters: list[asyncio.Future[None]] = []
        self._log = RateLimitedLog()
        self._clock_offset_s = 0.0
        self._clock_measured_monotonic_s = -math.inf
        self._opened_monotonic_s: float | None = None
        self._bus_off = False
        self._receive_failed: str | None = None
        self._reader_fd: int | None = None
        #: Link truth: why and since when (wall clock, monotonic) the link is down.
        self._down: tuple[str, float, float] | None = None
        self._tx_failures_in_row = 0
        self._rx_since_down = False
        self._operstate_checked_s = -math.inf
        #: The receive lag: the current window and the mean of the last complete one.
        self._lag_window_start_s: float | None = None
        self._lag_window_sum_s = 0.0
        self._lag_window_count = 0
        self._receive_lag_s: float | None = None
        self._last_lag_s = 0.0
        self._lag_max_s = 0.0
        self._rx_now_s = 0.0

    # ----------------------------------------------------------------- setup
    @property
    def can_filters(self) -> list[dict[str, Any]]:
        """Receive filters: exactly the ids this link uses, 11-bit only.

        The frames our two axes send (heartbeat, errors, encoder estimates), and
        the commands a host sends them, so that a second host commanding our
        axes is noticed (``foreign_commands``).
        """
        return [
            {"can_id": arbitration_id(node_id, cmd_id), "can_mask": 0x7FF, "extended": False}
            for node_id in sorted(self._by_node)
            for cmd_id in sorted(AXIS_TO_HOST | HOST_TO_AXIS)
        ]

    @property
    def codec(self) -> CanSimpleCodec:
        if self._codec is None:
            raise DriverOperationError(f"{self.name}: link is not open")
        return self._codec

    @property
    def is_open(self) -> bool:
        return self._bus is not None

    def _create_bus(self) -> can.BusABC:
        kwargs: dict[str, Any] = {"interface": self.interface, "channel": self.channel}
        if self.bitrate is not None:
            kwargs["bitrate"] = self.bitrate
        if self.interface in KERNEL_FILTER_INTERFACES:
            kwargs["can_filters"] = self.can_filters
        return can.Bus(**kwargs)

    async def open(self) -> None:
        if self._bus is not None:
            return
        codec = await asyncio.to_thread(CanSimpleCodec.load, self.dbc_path)
        try:
            bus = await asyncio.to_thread(self._create_bus)
        except Exception as exc:  # python-can raises CanError, OSError, ValueError, ImportError...
            raise DriverInitError(
                f"cannot open CAN interface {self.interface!r} channel {self.channel!r}: {exc}"
            ) from exc
        self._codec = codec
        self._bus = bus
        self._measure_clock_offset()
        self._opened_monotonic_s = time.monotonic()
        self._receive_failed = None
        loop = asyncio.get_running_loop()
        self._closed = asyncio.Event()
        # Frames are handled in the receive callback itself, a batch at a time: no queue and no task
        # switch per frame.
        if _has_fileno(bus):
            # Our own reader on the socket rather than python-can's: its reader lets a receive
            # error (ENETDOWN when the interface goes down) escape to the event loop unseen.
            self._reader_fd = int(bus.fileno())
            loop.add_reader(self._reader_fd, self._on_readable)
        else:
            self._rx_stop.clear()
            self._rx_thread = threading.Thread(target=self._receive_thread, args=(bus, loop),
                                               name=f"can-rx {self.channel}", daemon=True)
            self._rx_thread.start()
        logger.info(
            "CAN %s/%s open: left node %d (direction %+d), right node %d (direction %+d), gear %.4g",
            self.interface,
            self.channel,
            self._axes["left"].config.node_id,
            self._axes["left"].config.direction,
            self._axes["right"].config.node_id,
            self._axes["right"].config.direction,
            self.gear_ratio,
        )

    async def close(self) -> None:
        bus, rx_thread = self._bus, self._rx_thread
        if self._reader_fd is not None:
            with contextlib.suppress(Exception):
                asyncio.get_running_loop().remove_reader(self._reader_fd)
            self._reader_fd = None
        self._rx_thread = None
        self._bus = None
        if self._closed is not None:
            self._closed.set()
        for waiter in self._waiters:
            if not waiter.done():
                waiter.set_result(None)
        self._waiters.clear()
        if rx_thread is not None:
            self._rx_stop.set()
            await asyncio.to_thread(rx_thread.join, 1.0)  # up to its 0.1 s poll: off the loop
        if bus is not None:
            try:
                await asyncio.to_thread(bus.shutdown)
            except Exception:
                logger.exception("CAN %s/%s: shutting the bus down failed", self.interface, self.channel)
            logger.info("CAN %s/%s closed; counters %s", self.interface, self.channel, self.counters())

    async def run(self) -> None:
        """Frames are handled as they arrive (in the receive callback); this waits until the link closes."""
        closed = self._closed
        if closed is None or self._bus is None:
            raise DriverOperationError(f"{self.name}: run() before open()")
        await closed.wait()

    def counters(self) -> Mapping[str, int]:
        return dict(self._counters)

    def count_event(self, name: str, n: int = 1) -> None:
        """Add to one of the counters (used by the roles on this link)."""
        self._counters[name] = self._counters.get(name, 0) + n

    # ----------------------------------------------------------------- state
    def axis(self, side: str) -> AxisSnapshot:
        return self._axes[side].snapshot()

    def axes(self) -> tuple[AxisSnapshot, AxisSnapshot]:
        return self._axes["left"].snapshot(), self._axes["right"].snapshot()

    def axis_alive(self, side: str, now_monotonic_s: float | None = None) -> bool:
        heard = self._axes[side].heartbeat_monotonic_s
        now = time.monotonic() if now_monotonic_s is None else now_monotonic_s
        return heard is not None and now - heard <= self.heartbeat_timeout_s

    @property
    def bus_off(self) -> bool:
        """Set by a bus-off error frame; cleared by a restart or any valid frame from our axes."""
        return self._bus_off

    @property
    def down(self) -> str | None:
        """Why the link is down and since when ("CAN vcan0 is down since 12:00:01.234 (2.1 s): ..."), or None."""
        self._check_operstate()
        if self._down is None:
            return None
        cause, wall_s, mono_s = self._down
        since = time.strftime("%H:%M:%S", time.localtime(wall_s)) + f".{int(wall_s % 1 * 1000):03d}"
        return f"CAN {self.channel} is down since {since} ({time.monotonic() - mono_s:.2f} s): {cause}"

    @property
    def receive_lag_s(self) -> float | None:
        """Mean receive lag (kernel timestamp to handling) over the last complete window, None before one."""
        return self._receive_lag_s

    def _mark_down(self, cause: str) -> None:
        if self._down is None:
            self._down = (cause, time.time(), time.monotonic())
            self._counters["link_down"] += 1
            self._rx_since_down = False
            logger.error("CAN %s/%s: link down: %s", self.interface, self.channel, cause)

    def _maybe_up(self) -> None:
        if self._down is not None and self._rx_since_down and self._tx_failures_in_row == 0:
            logger.warning("CAN %s/%s: link up again after: %s", self.interface, self.channel, self._down[0])
            self._down = None

    def _check_operstate(self) -> None:
        if self.interface != "socketcan" or self._bus is None:
            return
        now = time.monotonic()
        if now - self._operstate_checked_s < OPERSTATE_INTERVAL_S:
            return
        self._operstate_checked_s = now
        try:  # sysfs: answered from memory, it does not block
            state = Path(f"/sys/class/net/{self.channel}/operstate").read_text().strip()
        except OSError:
            return
        if state == "down":
            self._mark_down("the interface's operstate is down")

    @property
    def receive_failed(self) -> str | None:
        """Why receiving stopped, if the receive thread died (e.g. the interface went down)."""
        return self._receive_failed

    @property
    def opened_monotonic_s(self) -> float | None:
        return self._opened_monotonic_s

    def add_estimate_listener(self, listener: EstimateListener) -> None:
        self._estimate_listeners.append(listener)

    def describe_errors(self, bits: int) -> str:
        names = self.codec.bit_names(CMD_HEARTBEAT, "Axis_Error", bits) if self._codec else []
        return "|".join(names) if names else "NONE"

    def state_name(self, state: int) -> str:
        if self._codec is None:
            return str(state)
        return self.codec.choice_name(CMD_HEARTBEAT, "Axis_State", state)

    async def wait_for(self, predicate: Callable[[], bool], timeout_s: float | None) -> bool:
        """Wait until ``predicate()`` holds, re-checked on every heartbeat or error report.

        Returns the predicate's value at the end (False on timeout or close).
        """
        loop = asyncio.get_running_loop()
        deadline = None if timeout_s is None else loop.time() + timeout_s
        while not predicate():
            if self._bus is None:
                return False
            remaining = None if deadline is None else deadline - loop.time()
            if remaining is not None and remaining <= 0.0:
                return False
            waiter: asyncio.Future[None] = loop.create_future()
            self._waiters.append(waiter)
            try:
                await asyncio.wait_for(waiter, remaining)
            except TimeoutError:
                return predicate()
            finally:
                if waiter in self._waiters:
                    self._waiters.remove(waiter)
        return True

    def _wake_waiters(self) -> None:
        waiters, self._waiters = self._waiters, []
        for waiter in waiters:
            if not waiter.done():
                waiter.set_result(None)

    # ------------------------------------------------------------- transmit
    def motor_turns_per_s(self, side: str, wheel_radps: float) -> float:
        """Wheel rad/s (forward positive) to this axis's motor turns/s."""
        axis = self._axes[side]
        return wheel_radps / (2.0 * math.pi) * self.gear_ratio * axis.config.direction

    def wheel_rad(self, side: str, motor_turns: float) -> float:
        """This axis's motor turns to wheel radians (forward positive)."""
        return motor_turns * self._wheel_rad_per_turn(self._axes[side])

    def _wheel_rad_per_turn(self, axis: _AxisRecord) -> float:
        return axis.config.direction / self.gear_ratio * 2.0 * math.pi

    def send_to_axis(self, side: str, cmd_id: int, signals: Mapping[str, float]) -> bool:
        """Encode and send one command to an axis; never raises. True if it went out."""
        if self._bus is None or self._codec is None:
            self._counters["tx_error"] += 1
            self._log.log("tx-closed", logging.WARNING, "CAN: send to a closed link dropped")
            return False
        node_id = self._axes[side].config.node_id
        try:
            msg = self._codec.encode(node_id, cmd_id, signals)
        except Exception as exc:  # cantools EncodeError, struct/overflow errors
            self._counters["encode_error"] += 1
            self._log.log(
                f"encode-{cmd_id}",
                logging.ERROR,
                "CAN: cannot encode %s for node %d with %s: %s",
                self._codec.name(cmd_id),
                node_id,
                dict(signals),
                exc,
            )
            return False
        return self._send(msg, self._codec.name(cmd_id), dict(signals))

    def request_from_axis(self, side: str, cmd_id: int) -> bool:
        """Ask an axis for a ``Get_*`` message with a remote (RTR) frame."""
        if self._bus is None or self._codec is None:
            return False
        msg = self._codec.remote_request(self._axes[side].config.node_id, cmd_id)
        return self._send(msg, self._codec.name(cmd_id), None)

    def _send(self, msg: can.Message, name: str | None, signals: dict[str, float] | None) -> bool:
        bus = self._bus
        if bus is None:
            return False
        try:
            bus.send(msg, timeout=0.0)
        except can.CanOperationError as exc:
            if _is_buffer_full(exc):
                self._counters["tx_full"] += 1
                self._log.log("tx-full", logging.WARNING, "CAN %s: transmit buffer full, frame dropped: %s",
                              self.channel, exc)
            else:
                self._on_send_failed(exc)
            return False
        except (can.CanError, OSError) as exc:
            self._on_send_failed(exc)
            return False
        self._counters["tx"] += 1
        self._tx_failures_in_row = 0
        self._maybe_up()
        if self._tap is not None:
            self._emit_tap("/can/tx", msg, time.monotonic(), name, signals,
                           finite=signals is not None and all(map(math.isfinite, signals.values())))
        return True

    def _on_send_failed(self, exc: Exception) -> None:
        self._counters["tx_error"] += 1
        self._tx_failures_in_row += 1
        self._log.log("tx-error", logging.ERROR, "CAN %s: send failed: %s", self.channel, exc)
        if self._tx_failures_in_row >= TX_FAILURES_DOWN:
            self._mark_down(f"{self._tx_failures_in_row} sends in a row failed: {exc}")

    # -------------------------------------------------------------- receive
    def _on_receive_error(self, exc: Exception) -> None:
        """The receive thread died (it stops on an error)."""
        self._counters["rx_errors"] += 1
        self._receive_failed = f"{type(exc).__name__}: {exc}"
        self._mark_down(f"receiving failed: {exc}")
        logger.error("CAN %s/%s: receiving failed and stopped: %s", self.interface, self.channel, exc)

    def _on_readable(self) -> None:
        """The socket has frames (or an error): take what is there, up to a batch, without blocking."""
        bus = self._bus
        for _ in range(RX_BATCH):
            if bus is None or self._bus is not bus:
                return
            try:
                msg = bus.recv(0)
            except (can.CanError, OSError) as exc:
                self._counters["rx_errors"] += 1
                self._mark_down(f"receive failed: {exc}")
                self._log.log("rx-error", logging.ERROR, "CAN %s: receive failed: %s", self.channel, exc)
                return
            if msg is None:
                return
            self._handle_frame(msg)

    def _receive_thread(self, bus: can.BusABC, loop: asyncio.AbstractEventLoop) -> None:
        """For interfaces without a file descriptor: wait for a frame, take the ones queued behind it,
        and hand the batch to the event loop in one call (one wake-up per batch, not per frame)."""
        while not self._rx_stop.is_set():
            try:
                msg = bus.recv(0.1)
                if msg is None:
                    continue
                batch = [msg]
                while len(batch) < RX_BATCH and (more := bus.recv(0)) is not None:
                    batch.append(more)
            except Exception as exc:
                if not self._rx_stop.is_set():
                    with contextlib.suppress(RuntimeError):  # the loop closed meanwhile
                        loop.call_soon_threadsafe(self._on_receive_error, exc)
                return
            try:
                loop.call_soon_threadsafe(self._handle_frames, bus, batch)
            except RuntimeError:  # the loop closed meanwhile
                return

    def _handle_frames(self, bus: can.BusABC, batch: list[can.Message]) -> None:
        for msg in batch:
            if self._bus is not bus:
                return  # closed (or reopened) since the batch was taken
            self._handle_frame(msg)

    def _handle_frame(self, msg: can.Message) -> None:
        try:
            self._dispatch(msg)
        except Exception:
            self._counters["dispatch_errors"] += 1
            self._log.log("dispatch", logging.ERROR, "CAN: frame %s could not be handled", msg, exc_info=True)

    def _measure_clock_offset(self) -> None:
        """Offset from the wall clock (frame timestamps) to the monotonic clock."""
        best_gap = math.inf
        best_offset = 0.0
        for _ in range(5):
            m0 = time.monotonic()
            wall = time.time()
            m1 = time.monotonic()
            if m1 - m0 < best_gap:
                best_gap = m1 - m0
                best_offset = 0.5 * (m0 + m1) - wall
        self._clock_offset_s = best_offset
        self._clock_measured_monotonic_s = time.monotonic()

    def _frame_time(self, msg: can.Message) -> float:
        self._rx_now_s = now = time.monotonic()
        stamp = msg.timestamp
        if not (isinstance(stamp, float | int) and math.isfinite(stamp) and stamp > 0.0):
            return now
        if now - self._clock_measured_monotonic_s > 10.0:
            self._measure_clock_offset()
        t = float(stamp) + self._clock_offset_s
        self._last_lag_s = max(0.0, now - t)
        if abs(t - now) > 0.25:
            # Either a backlog (then the offset is right) or a wall-clock step.
            previous = self._clock_offset_s
            self._measure_clock_offset()
            if abs(self._clock_offset_s - previous) > 0.05:
                self._counters["timestamp_resync"] += 1
                self._log.log("clock", logging.WARNING,
                              "CAN: wall clock moved by %.3f s against the monotonic clock; offset re-measured",
                              previous - self._clock_offset_s)
            t = float(stamp) + self._clock_offset_s
            self._last_lag_s = max(0.0, now - t)
        return min(t, now)

    def _measure_lag(self, now: float) -> None:
        lag_s = self._last_lag_s
        if lag_s > self._lag_max_s:
            self._lag_max_s = lag_s
            self._counters["rx_lag_max_ms"] = round(lag_s * 1000.0)
        if self._lag_window_start_s is None:
            self._lag_window_start_s = now
        self._lag_window_sum_s += lag_s
        self._lag_window_count += 1
        if now - self._lag_window_start_s >= RECEIVE_LAG_WINDOW_S:
            self._receive_lag_s = self._lag_window_sum_s / self._lag_window_count
            self._lag_window_start_s, self._lag_window_sum_s, self._lag_window_count = now, 0.0, 0

    def _dispatch(self, msg: can.Message) -> None:
        self._last_lag_s = 0.0
        t = self._frame_time(msg)
        self._measure_lag(self._rx_now_s)
        self._counters["rx"] += 1
        if self._down is not None:
            self._rx_since_down = True
            self._maybe_up()
        if msg.is_error_frame:
            self._on_error_frame(msg, t)
            return
        if msg.is_extended_id or msg.is_fd:
            self._counters["unknown_id"] += 1
            self._tap_rx(msg, t)
            return
        arbitration = msg.arbitration_id  # split_arbitration_id(), inline: every frame passes here
        node_id, cmd_id = (arbitration >> CMD_ID_BITS) & NODE_ID_MAX, arbitration & CMD_ID_MASK
        axis = self._by_node.get(node_id)
        if axis is None:
            self._counters["unknown_id"] += 1
            self._tap_rx(msg, t)
            return
        if msg.is_remote_frame:
            self._counters["remote_frames"] += 1
            self._tap_rx(msg, t)
            return
        codec = self.codec
        if cmd_id in HOST_TO_AXIS:
            self._counters["foreign_commands"] += 1
            self._log.log(
                f"foreign-{node_id}",
                logging.WARNING,
                "CAN: another host sends %s to ODrive node %d (%s): two masters on the bus",
                codec.name(cmd_id),
                node_id,
                axis.side,
            )
            self._tap_rx(msg, t)
            return
        if cmd_id not in AXIS_TO_HOST:
            self._counters["unknown_id"] += 1
            self._tap_rx(msg, t)
            return
        try:
            signals = codec.decode(cmd_id, msg.data)
        except FrameError as exc:
            self._counters["malformed"] += 1
            self._log.log(f"malformed-{cmd_id}", logging.WARNING, "CAN: node %d: malformed frame ignored: %s",
                          node_id, exc)
            self._tap_rx(msg, t)
            return
        name = codec.name(cmd_id)
        if codec.may_be_nonfinite(cmd_id) and not all(map(math.isfinite, signals.values())):
            self._counters["nonfinite"] += 1
            self._log.log(f"nonfinite-{cmd_id}", logging.WARNING,
                          "CAN: node %d: %s with non-finite values ignored: %s", node_id, name, signals)
            self._tap_rx(msg, t, name, signals)
            return
        self._bus_off = False
        if cmd_id == CMD_HEARTBEAT:
            self._on_heartbeat(axis, signals, t)
        elif cmd_id == CMD_GET_ENCODER_ESTIMATES:
            self._on_estimates(axis, signals, t)
        else:
            self._on_get_error(axis, signals)
        if self._tap is not None:
            self._emit_tap("/can/rx", msg, t, name, signals, finite=True)

    def _on_heartbeat(self, axis: _AxisRecord, signals: Mapping[str, float], t: float) -> None:
        self._counters["heartbeats"] += 1
        previous_error = axis.axis_error
        previous_state = axis.axis_state
        axis.heartbeat_monotonic_s = t
        axis.heartbeat_count += 1
        axis.axis_error = int(signals["Axis_Error"])
        axis.axis_state = int(signals["Axis_State"])
        axis.procedure_result = int(signals["Procedure_Result"])
        if axis.axis_error and axis.axis_error != previous_error:
            logger.warning(
                "ODrive node %d (%s) reports axis error 0x%08X (%s), state %s",
                axis.config.node_id,
                axis.side,
                axis.axis_error,
                self.describe_errors(axis.axis_error),
                self.state_name(axis.axis_state),
            )
            self.request_from_axis(axis.side, CMD_GET_ERROR)
        elif previous_error and not axis.axis_error:
            logger.info("ODrive node %d (%s): errors cleared", axis.config.node_id, axis.side)
        if axis.axis_state != previous_state and axis.heartbeat_count > 1:
            logger.info("ODrive node %d (%s): state %s -> %s", axis.config.node_id, axis.side,
                        self.state_name(previous_state), self.state_name(axis.axis_state))
        self._wake_waiters()

    def _on_get_error(self, axis: _AxisRecord, signals: Mapping[str, float]) -> None:
        axis.active_errors = int(signals["Active_Errors"])
        axis.disarm_reason = int(signals["Disarm_Reason"])
        if axis.active_errors or axis.disarm_reason:
            logger.warning(
                "ODrive node %d (%s): active errors 0x%08X (%s), disarm reason 0x%08X (%s)",
                axis.config.node_id,
                axis.side,
                axis.active_errors,
                self.describe_errors(axis.active_errors),
                axis.disarm_reason,
                self.describe_errors(axis.disarm_reason),
            )
        self._wake_waiters()

    def _on_estimates(self, axis: _AxisRecord, signals: Mapping[str, float], t: float) -> None:
        self._counters["encoder_estimates"] += 1
        to_wheel_rad = self._wheel_rad_per_turn(axis)
        pos_rad = signals["Pos_Estimate"] * to_wheel_rad
        vel_radps = signals["Vel_Estimate"] * to_wheel_rad
        axis.set_estimate(pos_rad, vel_radps, t)
        for listener in self._estimate_listeners:
            listener(axis.side, pos_rad, vel_radps, t)

    def _on_error_frame(self, msg: can.Message, t: float) -> None:
        self._counters["error_frames"] += 1
        classes, details = describe_error_frame(msg)
        if msg.arbitration_id & CAN_ERR_BUSOFF:
            self._counters["bus_off"] += 1
            self._bus_off = True
            self._log.log("bus-off", logging.ERROR, "CAN %s: controller is bus-off (%s)", self.channel, details)
        elif msg.arbitration_id & CAN_ERR_RESTARTED:
            self._bus_off = False
            self._log.log("restarted", logging.WARNING, "CAN %s: controller restarted", self.channel)
        else:
            self._log.log("error-frame", logging.WARNING, "CAN %s: error frame %s", self.channel, details)
        self._tap_rx(msg, t, "CAN_ERROR_FRAME", {**details, "classes": ",".join(classes)})

    def _tap_rx(self, msg: can.Message, t: float, name: str | None = None,
                signals: Mapping[str, Any] | None = None) -> None:
        if self._tap is not None:
            self._emit_tap("/can/rx", msg, t, name, signals)

    def _emit_tap(self, topic: str, msg: can.Message, t: float, name: str | None,
                  signals: Mapping[str, Any] | None, *, finite: bool = False) -> None:
        """One frame on the raw tap. ``finite``: ``signals`` is a fresh dict of finite numbers (a
        decoded frame that passed the finiteness check), which the record takes over as it is."""
        tap = self._tap
        if tap is None:
            return
        record: dict[str, Any] = {"t_monotonic_s": t}
        if topic == "/can/rx":
            record["lag_s"] = self._last_lag_s
        arbitration = msg.arbitration_id
        record["arbitration_id"] = arbitration
        record["dlc"] = msg.dlc
        record["data_hex"] = msg.data.hex()
        record["is_error_frame"] = bool(msg.is_error_frame)
        record["is_remote_frame"] = bool(msg.is_remote_frame)
        if not msg.is_error_frame and not msg.is_extended_id:
            record["node_id"] = (arbitration >> CMD_ID_BITS) & NODE_ID_MAX
        if name is not None:
            record["name"] = name
        if signals is not None:
            record["signals"] = signals if finite and type(signals) is dict else {
                key: (_json_safe(value) if isinstance(value, float) else value) for key, value in signals.items()
            }
        try:
            tap(topic, record)
        except Exception:
            self._counters["tap_errors"] += 1
            self._log.log("tap", logging.ERROR, "CAN: raw tap failed", exc_info=True)


def _has_fileno(bus: can.BusABC) -> bool:
    try:
        return int(bus.fileno()) >= 0
    except NotImplementedError:
        return False

