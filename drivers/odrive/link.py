"""ODrive CANSimple (firmware 0.6) over python-can: wheel actuator and wheel odometry.

One :class:`OdriveCanLink` owns the bus and the state of the two axes (left and
right wheel); :class:`OdriveWheels` (an :class:`~drivers.interfaces.Actuator`)
and :class:`WheelOdometry` (a :class:`~drivers.interfaces.PoseSource`) are
roles on top of it.

The wire protocol: the 11-bit arbitration id is ``node_id << 5 | cmd_id``; the
payloads are described by the project's DBC file (``config/odrive_cansimple.dbc``,
frame ids of node 0), and every frame is encoded and decoded through cantools
with it.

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
"""

from __future__ import annotations

import asyncio
import enum
import errno
import logging
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import cantools

from drivers.interfaces import (
    Actuator,
    DriverInitError,
    DriverOperationError,
    DriverTimeoutError,
    Fault,
    Link,
    PoseSource,
    RawTap,
)
from service.tracking.kinematics import integrate_arc, twist_from_wheel_speeds
from service.tracking.types import DriveCommand, Pose2D, PoseSample, Twist2D, WheelFeedback, WheelSpeeds

logger = logging.getLogger(__name__)

#: CANSimple command ids (firmware 0.6); equal to the DBC frame ids of node 0.
CMD_HEARTBEAT = 0x01
CMD_GET_ERROR = 0x03
CMD_SET_AXIS_STATE = 0x07
CMD_GET_ENCODER_ESTIMATES = 0x09
CMD_SET_CONTROLLER_MODE = 0x0B
CMD_SET_INPUT_VEL = 0x0D
CMD_CLEAR_ERRORS = 0x18

NODE_ID_MAX = 0x3F
CMD_ID_BITS = 5
CMD_ID_MASK = 0x1F

#: The DBC messages this driver needs, by command id, with the signals it uses.
REQUIRED_MESSAGES: Mapping[int, tuple[str, tuple[str, ...]]] = {
    CMD_HEARTBEAT: ("Heartbeat", ("Axis_Error", "Axis_State", "Procedure_Result", "Trajectory_Done_Flag")),
    CMD_GET_ERROR: ("Get_Error", ("Active_Errors", "Disarm_Reason")),
    CMD_SET_AXIS_STATE: ("Set_Axis_State", ("Axis_Requested_State",)),
    CMD_GET_ENCODER_ESTIMATES: ("Get_Encoder_Estimates", ("Pos_Estimate", "Vel_Estimate")),
    CMD_SET_CONTROLLER_MODE: ("Set_Controller_Mode", ("Control_Mode", "Input_Mode")),
    CMD_SET_INPUT_VEL: ("Set_Input_Vel", ("Input_Vel", "Input_Torque_FF")),
    CMD_CLEAR_ERRORS: ("Clear_Errors", ("Identify",)),
}

#: Frames an axis sends to the host: the ones this driver reads.
_AXIS_TO_HOST = frozenset({CMD_HEARTBEAT, CMD_GET_ERROR, CMD_GET_ENCODER_ESTIMATES})
#: Frames a host sends to an axis: seeing one means another host commands our axes.
_HOST_TO_AXIS = frozenset({CMD_SET_AXIS_STATE, CMD_SET_CONTROLLER_MODE, CMD_SET_INPUT_VEL, CMD_CLEAR_ERRORS})


class AxisState(enum.IntEnum):
    """ODrive ``AxisState`` values this driver uses (the full table is in the DBC)."""

    UNDEFINED = 0
    IDLE = 1
    CLOSED_LOOP_CONTROL = 8


class ControlMode(enum.IntEnum):
    VOLTAGE_CONTROL = 0
    TORQUE_CONTROL = 1
    VELOCITY_CONTROL = 2
    POSITION_CONTROL = 3


class InputMode(enum.IntEnum):
    INACTIVE = 0
    PASSTHROUGH = 1
    VEL_RAMP = 2


#: ``ODrive.Error`` bit set by the velocity watchdog.
WATCHDOG_TIMER_EXPIRED = 0x0100_0000

#: Wheel sides, in the order the driver sends to them.
SIDES: tuple[str, str] = ("left", "right")

#: Interfaces whose ``can_filters`` are applied by the kernel, which delivers
#: error frames whatever the id filters say (SocketCAN's CAN_RAW_ERR_FILTER).
#: Elsewhere python-can filters in software and would drop error frames, so the
#: link applies the same filter itself after looking for error frames.
_KERNEL_FILTER_INTERFACES = frozenset({"socketcan"})

#: A commanded motor speed beyond this is a bug upstream, not a command (turns/s).
_MAX_COMMAND_TURNS_PER_S = 1.0e4

# SocketCAN error frames (linux/can/error.h): error class bits in the id ...
_CAN_ERR_CLASSES: tuple[tuple[int, str], ...] = (
    (0x001, "tx-timeout"),
    (0x002, "lost-arbitration"),
    (0x004, "controller"),
    (0x008, "protocol-violation"),
    (0x010, "transceiver"),
    (0x020, "no-ack"),
    (0x040, "bus-off"),
    (0x080, "bus-error"),
    (0x100, "controller-restarted"),
    (0x200, "error-counters"),
)
CAN_ERR_CRTL = 0x004
CAN_ERR_BUSOFF = 0x040
CAN_ERR_RESTARTED = 0x100
# ... and the controller status in data[1].
_CAN_ERR_CRTL_BITS: tuple[tuple[int, str], ...] = (
    (0x01, "rx-overflow"),
    (0x02, "tx-overflow"),
    (0x04, "rx-warning"),
    (0x08, "tx-warning"),
    (0x10, "rx-passive"),
    (0x20, "tx-passive"),
    (0x40, "back-to-error-active"),
)

_COUNTER_NAMES: tuple[str, ...] = (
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
)


def arbitration_id(node_id: int, cmd_id: int) -> int:
    """The CANSimple 11-bit id ``node_id << 5 | cmd_id``."""
    if not 0 <= node_id <= NODE_ID_MAX:
        raise ValueError(f"CANSimple node id must be 0..{NODE_ID_MAX}, got {node_id}")
    if not 0 <= cmd_id <= CMD_ID_MASK:
        raise ValueError(f"CANSimple command id must be 0..{CMD_ID_MASK}, got {cmd_id}")
    return (node_id << CMD_ID_BITS) | cmd_id


def split_arbitration_id(arb_id: int) -> tuple[int, int]:
    """``(node_id, cmd_id)`` of an 11-bit CANSimple id."""
    return (arb_id >> CMD_ID_BITS) & NODE_ID_MAX, arb_id & CMD_ID_MASK


def describe_error_frame(msg: can.Message) -> tuple[list[str], dict[str, Any]]:
    """The SocketCAN error classes of an error frame, and its details."""
    classes = [name for bit, name in _CAN_ERR_CLASSES if msg.arbitration_id & bit]
    details: dict[str, Any] = {"classes": classes}
    data = bytes(msg.data)
    if msg.arbitration_id & CAN_ERR_CRTL and len(data) > 1:
        details["controller"] = [name for bit, name in _CAN_ERR_CRTL_BITS if data[1] & bit]
    if len(data) >= 8:
        details["tx_error_count"] = data[6]
        details["rx_error_count"] = data[7]
    return classes, details


class FrameError(ValueError):
    """A frame whose id is one of ours but whose payload is not what the DBC says."""


class CanSimpleCodec:
    """The project's DBC, made node-aware: CANSimple frames in and out through cantools."""

    def __init__(self, db: Any, source: str = "<dbc>") -> None:
        self._source = source
        self._by_cmd: dict[int, Any] = {}
        for cmd_id, (name, signal_names) in REQUIRED_MESSAGES.items():
            try:
                message = db.get_message_by_name(name)
            except KeyError:
                raise DriverInitError(f"{source}: DBC has no message {name!r} (CANSimple 0x{cmd_id:02X})") from None
            if message.frame_id != cmd_id:
                raise DriverInitError(
                    f"{source}: DBC message {name!r} has frame id 0x{message.frame_id:X}, "
                    f"expected 0x{cmd_id:02X} (the id of node 0)"
                )
            present = {signal.name for signal in message.signals}
            missing = [s for s in signal_names if s not in present]
            if missing:
                raise DriverInitError(f"{source}: DBC message {name!r} lacks signals {missing}")
            self._by_cmd[cmd_id] = message

    @classmethod
    def load(cls, path: Path) -> CanSimpleCodec:
        """Load and check the DBC; raise :class:`DriverInitError` naming the file."""
        try:
            db = cantools.database.load_file(str(path), database_format="dbc", strict=True)
        except FileNotFoundError:
            raise DriverInitError(f"ODrive DBC file not found: {path}") from None
        except Exception as exc:  # cantools raises several parse error types
            raise DriverInitError(f"ODrive DBC file {path} cannot be parsed: {exc}") from exc
        return cls(db, source=str(path))

    def message(self, cmd_id: int) -> Any:
        return self._by_cmd[cmd_id]

    def name(self, cmd_id: int) -> str | None:
        message = self._by_cmd.get(cmd_id)
        return None if message is None else str(message.name)

    def encode(self, node_id: int, cmd_id: int, signals: Mapping[str, float]) -> can.Message:
        message = self._by_cmd[cmd_id]
        data = message.encode(dict(signals), scaling=True, strict=True)
        return can.Message(
            arbitration_id=arbitration_id(node_id, cmd_id),
            data=data,
            is_extended_id=False,
        )

    def remote_request(self, node_id: int, cmd_id: int) -> can.Message:
        """An RTR frame asking the axis for a ``Get_*`` message."""
        message = self._by_cmd[cmd_id]
        return can.Message(
            arbitration_id=arbitration_id(node_id, cmd_id),
            is_extended_id=False,
            is_remote_frame=True,
            dlc=message.length,
        )

    def decode(self, cmd_id: int, data: bytes) -> dict[str, float]:
        """Decode a payload of ``cmd_id``; raise :class:`FrameError` for a wrong length."""
        message = self._by_cmd[cmd_id]
        if len(data) != message.length:
            raise FrameError(f"{message.name}: {len(data)} data bytes, the DBC says {message.length}")
        try:
            decoded = message.decode(data, decode_choices=False, scaling=True)
        except Exception as exc:  # cantools DecodeError and struct errors
            raise FrameError(f"{message.name}: cannot decode {data.hex()}: {exc}") from exc
        return {str(k): float(v) for k, v in decoded.items()}

    def bit_names(self, cmd_id: int, signal_name: str, bits: int) -> list[str]:
        """Names (from the DBC value table) of the bits set in a bit-field signal."""
        signal = self._by_cmd[cmd_id].get_signal_by_name(signal_name)
        choices = signal.choices or {}
        names: list[str] = []
        for bit in range(32):
            if bits & (1 << bit):
                name = choices.get(1 << bit)
                names.append(str(name) if name is not None else f"bit{bit}")
        return names

    def choice_name(self, cmd_id: int, signal_name: str, value: int) -> str:
        signal = self._by_cmd[cmd_id].get_signal_by_name(signal_name)
        name = (signal.choices or {}).get(value)
        return str(name) if name is not None else str(value)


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

    def snapshot(self) -> AxisSnapshot:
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


class _RateLimitedLog:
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


class _NotifierErrorListener(can.Listener):
    """Receives the receive thread's exception (python-can calls ``on_error``)."""

    def __init__(self, on_error: Callable[[Exception], None]) -> None:
        self._on_error = on_error

    def on_message_received(self, msg: can.Message) -> None:
        return None

    def on_error(self, exc: Exception) -> None:
        self._on_error(exc)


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
        self._notifier: can.Notifier | None = None
        self._notifier_threaded = False
        self._reader: can.AsyncBufferedReader | None = None
        self._counters: dict[str, int] = dict.fromkeys(_COUNTER_NAMES, 0)
        self._estimate_listeners: list[EstimateListener] = []
        self._waiters: list[asyncio.Future[None]] = []
        self._log = _RateLimitedLog()
        self._clock_offset_s = 0.0
        self._clock_measured_monotonic_s = -math.inf
        self._opened_monotonic_s: float | None = None
        self._bus_off = False
        self._receive_failed: str | None = None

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
            for cmd_id in sorted(_AXIS_TO_HOST | _HOST_TO_AXIS)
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
        if self.interface in _KERNEL_FILTER_INTERFACES:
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
        self._reader = can.AsyncBufferedReader()
        self._notifier_threaded = not _has_fileno(bus)
        self._notifier = can.Notifier(
            bus, [self._reader, _NotifierErrorListener(self._on_receive_error)], timeout=0.1, loop=loop
        )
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
        notifier, bus = self._notifier, self._bus
        self._notifier = None
        self._bus = None
        self._reader = None
        for waiter in self._waiters:
            if not waiter.done():
                waiter.set_result(None)
        self._waiters.clear()
        if notifier is not None:
            try:
                if self._notifier_threaded:
                    # Joins the receive thread (up to its 0.1 s poll): off the loop.
                    await asyncio.to_thread(notifier.stop, 1.0)
                else:
                    notifier.stop()
            except Exception:
                logger.exception("CAN %s/%s: stopping the receiver failed", self.interface, self.channel)
        if bus is not None:
            try:
                await asyncio.to_thread(bus.shutdown)
            except Exception:
                logger.exception("CAN %s/%s: shutting the bus down failed", self.interface, self.channel)
            logger.info("CAN %s/%s closed; counters %s", self.interface, self.channel, self.counters())

    async def run(self) -> None:
        reader = self._reader
        if reader is None:
            raise DriverOperationError(f"{self.name}: run() before open()")
        while True:
            msg = await reader.get_message()
            try:
                self._dispatch(msg)
            except Exception:
                self._counters["dispatch_errors"] += 1
                self._log.log("dispatch", logging.ERROR, "CAN: frame %s could not be handled", msg, exc_info=True)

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
        axis = self._axes[side]
        return motor_turns * axis.config.direction / self.gear_ratio * 2.0 * math.pi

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
                self._counters["tx_error"] += 1
                self._log.log("tx-error", logging.ERROR, "CAN %s: send failed: %s", self.channel, exc)
            return False
        except (can.CanError, OSError) as exc:
            self._counters["tx_error"] += 1
            self._log.log("tx-error", logging.ERROR, "CAN %s: send failed: %s", self.channel, exc)
            return False
        self._counters["tx"] += 1
        if self._tap is not None:
            self._emit_tap("/can/tx", msg, time.monotonic(), name, signals)
        return True

    # -------------------------------------------------------------- receive
    def _on_receive_error(self, exc: Exception) -> None:
        self._counters["rx_errors"] += 1
        self._receive_failed = f"{type(exc).__name__}: {exc}"
        logger.error("CAN %s/%s: receiving failed and stopped: %s", self.interface, self.channel, exc)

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
        now = time.monotonic()
        stamp = msg.timestamp
        if not (isinstance(stamp, float | int) and math.isfinite(stamp) and stamp > 0.0):
            return now
        if now - self._clock_measured_monotonic_s > 10.0:
            self._measure_clock_offset()
        t = float(stamp) + self._clock_offset_s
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
        return min(t, now)

    def _dispatch(self, msg: can.Message) -> None:
        t = self._frame_time(msg)
        self._counters["rx"] += 1
        if msg.is_error_frame:
            self._on_error_frame(msg, t)
            return
        if msg.is_extended_id or msg.is_fd:
            self._counters["unknown_id"] += 1
            self._tap_rx(msg, t)
            return
        node_id, cmd_id = split_arbitration_id(msg.arbitration_id)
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
        if cmd_id in _HOST_TO_AXIS:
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
        if cmd_id not in _AXIS_TO_HOST:
            self._counters["unknown_id"] += 1
            self._tap_rx(msg, t)
            return
        try:
            signals = codec.decode(cmd_id, bytes(msg.data))
        except FrameError as exc:
            self._counters["malformed"] += 1
            self._log.log(f"malformed-{cmd_id}", logging.WARNING, "CAN: node %d: malformed frame ignored: %s",
                          node_id, exc)
            self._tap_rx(msg, t)
            return
        name = codec.name(cmd_id)
        if not all(math.isfinite(v) for v in signals.values()):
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
        self._tap_rx(msg, t, name, signals)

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
        pos_rad = self.wheel_rad(axis.side, signals["Pos_Estimate"])
        vel_radps = self.wheel_rad(axis.side, signals["Vel_Estimate"])
        axis.wheel_pos_rad = pos_rad
        axis.wheel_vel_radps = vel_radps
        axis.estimate_monotonic_s = t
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
                  signals: Mapping[str, Any] | None) -> None:
        tap = self._tap
        if tap is None:
            return
        record: dict[str, Any] = {
            "t_monotonic_s": t,
            "arbitration_id": int(msg.arbitration_id),
            "dlc": int(msg.dlc),
            "data_hex": bytes(msg.data).hex(),
            "is_error_frame": bool(msg.is_error_frame),
            "is_remote_frame": bool(msg.is_remote_frame),
        }
        if not msg.is_error_frame and not msg.is_extended_id:
            record["node_id"] = split_arbitration_id(msg.arbitration_id)[0]
        if name is not None:
            record["name"] = name
        if signals is not None:
            record["signals"] = {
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


class OdriveWheels(Actuator):
    """The two wheel axes as the rover's actuator.

    ``arm_timeout_s`` bounds :meth:`arm` (errors cleared, then closed-loop
    control confirmed by the heartbeats of both axes).
    """

    name = "odrive_wheels"

    def __init__(self, link: OdriveCanLink, *, arm_timeout_s: float = 2.0,
                 disarm_confirm_timeout_s: float = 0.5) -> None:
        if not arm_timeout_s > 0.0:
            raise ValueError(f"arm_timeout_s must be > 0, got {arm_timeout_s!r}")
        self._link = link
        self._arm_timeout_s = arm_timeout_s
        self._disarm_confirm_timeout_s = disarm_confirm_timeout_s
        self._armed = False
        #: Heartbeat counts at arming: later heartbeats must still say closed loop.
        self._armed_counts: dict[str, int] = {}
        self._log = _RateLimitedLog()

    @property
    def armed(self) -> bool:
        return self._armed

    def _label(self, side: str) -> str:
        return f"ODrive node {self._link.axis(side).node_id} ({side})"

    async def wait_available(self) -> None:
        link = self._link
        await link.wait_for(lambda: all(link.axis_alive(side) for side in SIDES), None)
        if not all(link.axis_alive(side) for side in SIDES):
            raise DriverOperationError(f"{link.name}: link closed while waiting for the axes")
        logger.info("both ODrive axes heard: %s", ", ".join(self._describe(side) for side in SIDES))

    def _describe(self, side: str) -> str:
        axis = self._link.axis(side)
        return (f"{self._label(side)} {self._link.state_name(axis.axis_state)}"
                f" error 0x{axis.axis_error:08X}")

    def _zero_velocity(self) -> None:
        for side in SIDES:
            self._link.send_to_axis(side, CMD_SET_INPUT_VEL, {"Input_Vel": 0.0, "Input_Torque_FF": 0.0})

    def _request_state(self, side: str, state: AxisState) -> None:
        self._link.send_to_axis(side, CMD_SET_AXIS_STATE, {"Axis_Requested_State": int(state)})

    def _request_closed_loop(self, side: str) -> None:
        link = self._link
        link.send_to_axis(side, CMD_SET_CONTROLLER_MODE, {
            "Control_Mode": int(ControlMode.VELOCITY_CONTROL),
            "Input_Mode": int(InputMode.PASSTHROUGH),
        })
        link.send_to_axis(side, CMD_SET_INPUT_VEL, {"Input_Vel": 0.0, "Input_Torque_FF": 0.0})
        self._request_state(side, AxisState.CLOSED_LOOP_CONTROL)

    def _idle_best_effort(self) -> None:
        self._zero_velocity()
        for side in SIDES:
            self._request_state(side, AxisState.IDLE)

    async def arm(self) -> None:
        link = self._link
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self._arm_timeout_s
        self._armed = False

        def remaining() -> float:
            return max(0.0, deadline - loop.time())

        if not await link.wait_for(lambda: all(link.axis_alive(s) for s in SIDES), remaining()):
            silent = [self._label(s) for s in SIDES if not link.axis_alive(s)]
            raise DriverTimeoutError(f"arm: no heartbeat from {', '.join(silent)} within {self._arm_timeout_s:.2f} s")

        errored = [s for s in SIDES if link.axis(s).axis_error]
        if errored:
            counts = {s: link.axis(s).heartbeat_count for s in errored}
            for side in errored:
                axis = link.axis(side)
                logger.info("arm: clearing error 0x%08X (%s) on %s", axis.axis_error,
                            link.describe_errors(axis.axis_error), self._label(side))
                link.send_to_axis(side, CMD_CLEAR_ERRORS, {"Identify": 0})

            def cleared() -> bool:
                return all(link.axis(s).heartbeat_count > counts[s] and not link.axis(s).axis_error for s in errored)

            def decided() -> bool:
                # One heartbeat may have left the axis before the clear did; the second one tells.
                return cleared() or any(
                    link.axis(s).heartbeat_count >= counts[s] + 2 and link.axis(s).axis_error for s in errored)

            await link.wait_for(decided, remaining())
            if not cleared():
                for side in errored:
                    axis = link.axis(side)
                    if axis.axis_error:
                        raise DriverOperationError(
                            f"arm: {self._label(side)} still reports axis error 0x{axis.axis_error:08X} "
                            f"({link.describe_errors(axis.axis_error)}) after Clear_Errors"
                        )
                raise DriverTimeoutError(
                    f"arm: no heartbeat after Clear_Errors from {', '.join(self._label(s) for s in errored)}"
                )

        counts = {s: link.axis(s).heartbeat_count for s in SIDES}
        for side in SIDES:
            self._request_closed_loop(side)
        last_request = loop.time()

        def confirmed(side: str) -> bool:
            axis = link.axis(side)
            return axis.heartbeat_count > counts[side] and axis.axis_state == AxisState.CLOSED_LOOP_CONTROL

        def settled() -> bool:
            return all(confirmed(s) for s in SIDES) or any(
                link.axis(s).heartbeat_count > counts[s] and link.axis(s).axis_error for s in SIDES)

        while True:
            for side in SIDES:
                axis = link.axis(side)
                if axis.heartbeat_count > counts[side] and axis.axis_error:
                    self._idle_best_effort()
                    raise DriverOperationError(
                        f"arm: {self._label(side)} reports axis error 0x{axis.axis_error:08X} "
                        f"({link.describe_errors(axis.axis_error)}) instead of entering CLOSED_LOOP_CONTROL"
                    )
            if all(confirmed(s) for s in SIDES):
                break
            if remaining() <= 0.0 or not link.is_open:
                self._idle_best_effort()
                pending = [s for s in SIDES if not confirmed(s)]
                detail = "; ".join(f"{self._label(s)} last said {self._link.state_name(link.axis(s).axis_state)}"
                                   for s in pending)
                raise DriverTimeoutError(
                    f"arm: CLOSED_LOOP_CONTROL not confirmed within {self._arm_timeout_s:.2f} s: {detail}"
                )
            await link.wait_for(settled, min(0.1, remaining()))
            # Keep the axes' watchdog fed while waiting, and repeat a request that may have been lost.
            self._zero_velocity()
            if loop.time() - last_request > 0.5:
                for side in SIDES:
                    if not confirmed(side):
                        self._request_closed_loop(side)
                last_request = loop.time()

        self._armed_counts = {s: link.axis(s).heartbeat_count for s in SIDES}
        self._armed = True
        logger.info("armed: %s", ", ".join(self._describe(side) for side in SIDES))

    def send(self, command: DriveCommand) -> None:
        link = self._link
        if not self._armed:
            link.count_event("commands_while_disarmed")
            return
        wheels = command.wheels
        left = link.motor_turns_per_s("left", wheels.left_radps)
        right = link.motor_turns_per_s("right", wheels.right_radps)
        if not all(math.isfinite(v) and abs(v) <= _MAX_COMMAND_TURNS_PER_S for v in (left, right)):
            link.count_event("nonfinite_commands")
            self._log.log("nonfinite", logging.ERROR,
                          "wheel command ignored: left %r rad/s, right %r rad/s", wheels.left_radps,
                          wheels.right_radps)
            return
        link.send_to_axis("left", CMD_SET_INPUT_VEL, {"Input_Vel": left, "Input_Torque_FF": 0.0})
        link.send_to_axis("right", CMD_SET_INPUT_VEL, {"Input_Vel": right, "Input_Torque_FF": 0.0})

    async def disarm(self) -> None:
        link = self._link
        self._armed = False
        try:
            self._idle_best_effort()
            alive = [s for s in SIDES if link.axis_alive(s)]
            if not alive or not link.is_open:
                return
            ok = await link.wait_for(
                lambda: all(link.axis(s).axis_state == AxisState.IDLE for s in alive),
                self._disarm_confirm_timeout_s,
            )
            if ok:
                logger.info("disarmed: %s", ", ".join(self._describe(side) for side in SIDES))
            else:
                logger.warning("disarm: IDLE not confirmed within %.2f s: %s", self._disarm_confirm_timeout_s,
                               ", ".join(self._describe(side) for side in SIDES))
        except Exception:
            logger.exception("disarm failed (best effort)")

    def feedback(self) -> WheelFeedback | None:
        left, right = self._link.axes()
        if (left.wheel_vel_radps is None or right.wheel_vel_radps is None
                or left.estimate_monotonic_s is None or right.estimate_monotonic_s is None):
            return None
        return WheelFeedback(
            speeds=WheelSpeeds(left_radps=left.wheel_vel_radps, right_radps=right.wheel_vel_radps),
            left_pos_rad=left.wheel_pos_rad,
            right_pos_rad=right.wheel_pos_rad,
            measured_monotonic_s=max(left.estimate_monotonic_s, right.estimate_monotonic_s),
        )

    def fault(self) -> Fault | None:
        link = self._link
        now = time.monotonic()
        if link.receive_failed is not None:
            return Fault(f"CAN {link.channel}: receiving stopped: {link.receive_failed}")
        if link.bus_off:
            return Fault(f"CAN {link.channel}: controller is bus-off")
        opened = link.opened_monotonic_s
        for side in SIDES:
            axis = link.axis(side)
            if axis.heartbeat_monotonic_s is None:
                if opened is not None and now - opened > link.heartbeat_timeout_s:
                    return Fault(f"{self._label(side)}: no heartbeat heard since the link opened")
                continue
            age = now - axis.heartbeat_monotonic_s
            if age > link.heartbeat_timeout_s:
                return Fault(f"{self._label(side)}: no heartbeat for {age:.2f} s "
                             f"(timeout {link.heartbeat_timeout_s:.2f} s)")
        for side in SIDES:
            axis = link.axis(side)
            if axis.axis_error:
                text = (f"{self._label(side)} reports axis error 0x{axis.axis_error:08X} "
                        f"({link.describe_errors(axis.axis_error)}), state {link.state_name(axis.axis_state)}")
                if axis.disarm_reason:
                    text += f", disarm reason 0x{axis.disarm_reason:08X} ({link.describe_errors(axis.disarm_reason)})"
                return Fault(text)
        if self._armed:
            for side in SIDES:
                axis = link.axis(side)
                if (axis.heartbeat_count > self._armed_counts.get(side, 0)
                        and axis.axis_state != AxisState.CLOSED_LOOP_CONTROL):
                    return Fault(f"{self._label(side)} left closed-loop control on its own: "
                                 f"now {link.state_name(axis.axis_state)}")
        return None


@dataclass(slots=True)
class _WheelTrack:
    pos_rad: float | None = None
    vel_radps: float = 0.0
    t_s: float = 0.0
    used_pos_rad: float = 0.0
    fresh: bool = False
    reject_streak: int = 0


class WheelOdometry(PoseSource):
    """Pose from the encoder estimates of both wheels.

    Each time both wheels have a new estimate, the position deltas give the
    distance and heading change by the inverse of (25)-(26) in NED (a faster
    left wheel turns the rover with positive ``w``, to its right), and the pose
    moves by exact arc integration. The sample is stamped with the newer
    frame's receive time; the twist comes from the velocity estimates.

    A position step larger than ``max_wheel_speed_radps`` allows in the time
    between two frames (plus ``jump_tolerance_rad``) is counted and ignored;
    after ``rebaseline_after`` such steps in a row (an encoder that really
    restarted from another count, e.g. a rebooted axis) the new position is
    taken as the new reference without moving the pose. The time between two
    frames is taken as at least ``min_jump_interval_s``: adapters that deliver
    frames in batches (USB, serial) stamp them closer together than they were
    measured.

    After a gap of more than ``max_estimate_gap_s`` without estimates from a
    wheel, its next estimate is also taken as a new reference: what the wheel
    did in the gap is unknown, and a gap is what a rebooting axis looks like
    (its position count restarts at 0). A gap that long is a heartbeat fault
    already, so the daemon has stopped tracking by then.
    """

    name = "wheel_odometry"

    def __init__(
        self,
        link: OdriveCanLink,
        *,
        wheel_radius_m: float,
        track_width_m: float,
        initial_pose: Pose2D,
        max_wheel_speed_radps: float = 100.0,
        jump_tolerance_rad: float = 0.05,
        min_jump_interval_s: float = 0.05,
        max_estimate_gap_s: float = 0.5,
        rebaseline_after: int = 3,
    ) -> None:
        for label, value in (("wheel_radius_m", wheel_radius_m), ("track_width_m", track_width_m),
                             ("max_wheel_speed_radps", max_wheel_speed_radps)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"WheelOdometry.{label} must be > 0, got {value!r}")
        self._link = link
        self._R_m = wheel_radius_m
        self._D_w_m = track_width_m
        self._initial_pose = initial_pose
        self._max_wheel_speed_radps = max_wheel_speed_radps
        self._jump_tolerance_rad = jump_tolerance_rad
        self._min_jump_interval_s = min_jump_interval_s
        self._max_estimate_gap_s = max_estimate_gap_s
        self._rebaseline_after = rebaseline_after
        self._tracks: dict[str, _WheelTrack] = {side: _WheelTrack() for side in SIDES}
        self._pose: Pose2D | None = None
        self._sample: PoseSample | None = None
        self._log = _RateLimitedLog()
        link.add_estimate_listener(self._on_estimate)

    def latest(self) -> PoseSample | None:
        return self._sample

    def _on_estimate(self, side: str, pos_rad: float, vel_radps: float, t_s: float) -> None:
        track = self._tracks[side]
        if not (math.isfinite(pos_rad) and math.isfinite(vel_radps)):
            self._link.count_event("nonfinite")
            return
        if track.pos_rad is not None and t_s - track.t_s > self._max_estimate_gap_s:
            self._link.count_event("odometry_rebaselines")
            logger.warning("odometry: no %s wheel estimate for %.2f s; its position %.3f rad is the new reference "
                           "(the pose does not move by the %.3f rad change)", side, t_s - track.t_s, pos_rad,
                           pos_rad - track.pos_rad)
            track.used_pos_rad += pos_rad - track.pos_rad
        elif track.pos_rad is not None:
            dt_s = max(self._min_jump_interval_s, t_s - track.t_s)
            allowed_rad = 1.5 * self._max_wheel_speed_radps * dt_s + self._jump_tolerance_rad
            step_rad = pos_rad - track.pos_rad
            if abs(step_rad) > allowed_rad:
                track.reject_streak += 1
                self._link.count_event("odometry_jumps")
                if track.reject_streak < self._rebaseline_after:
                    self._log.log(f"jump-{side}", logging.WARNING,
                                  "odometry: %s wheel jumped %.3f rad in %.4f s (at most %.3f possible); ignored",
                                  side, step_rad, dt_s, allowed_rad)
                    return
                self._link.count_event("odometry_rebaselines")
                logger.warning("odometry: %s wheel position moved %.3f rad for %d frames in a row; "
                               "taking it as the new reference (the pose does not move by it)",
                               side, step_rad, track.reject_streak)
                track.used_pos_rad += step_rad
        track.reject_streak = 0
        track.pos_rad = pos_rad
        track.vel_radps = vel_radps
        track.t_s = t_s
        track.fresh = True
        if all(self._tracks[s].fresh for s in SIDES):
            self._integrate()

    def _integrate(self) -> None:
        left, right = self._tracks["left"], self._tracks["right"]
        assert left.pos_rad is not None and right.pos_rad is not None
        if self._pose is None:
            self._pose = self._initial_pose
        else:
            ds_left_m = self._R_m * (left.pos_rad - left.used_pos_rad)
            ds_right_m = self._R_m * (right.pos_rad - right.used_pos_rad)
            distance_m = 0.5 * (ds_left_m + ds_right_m)
            # NED: a left wheel running ahead turns the rover clockwise (positive theta).
            dtheta_rad = (ds_left_m - ds_right_m) / self._D_w_m
            # The arc depends only on distance and heading change: integrate over a unit "time".
            self._pose = integrate_arc(self._pose, distance_m, dtheta_rad, 1.0)
        left.used_pos_rad = left.pos_rad
        right.used_pos_rad = right.pos_rad
        left.fresh = right.fresh = False
        twist: Twist2D = twist_from_wheel_speeds(WheelSpeeds(left.vel_radps, right.vel_radps), self._R_m, self._D_w_m)
        self._sample = PoseSample(
            pose=self._pose,
            twist=twist,
            measured_monotonic_s=max(left.t_s, right.t_s),
            source=self.name,
        )
