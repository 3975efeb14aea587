"""The simulated ODrive rover: two emulated CANSimple axes with the diff-drive plant behind them.

:class:`SimulatedOdriveRover` sits on any python-can bus (``virtual`` in-process,
``socketcan``/``vcan0`` as its own process) and speaks ODrive CANSimple
(firmware 0.6 ids) with the project's DBC, like a real pair of axes:

- a cyclic ``Heartbeat`` (axis error, state, procedure result) and cyclic
  ``Get_Encoder_Estimates`` (motor turns and turns/s, from the plant's measured
  wheel positions times the gear ratio and the direction sign);
- ``Set_Axis_State`` (IDLE, CLOSED_LOOP_CONTROL; closed loop is refused while
  the axis has an error), ``Set_Controller_Mode``, ``Set_Input_Vel`` (obeyed
  only in closed loop with velocity control; otherwise the wheel is told 0 and
  coasts to a stop through the plant), ``Clear_Errors`` (clears, does not
  re-arm), and remote requests (RTR) for ``Get_Error``;
- a velocity watchdog like ``axis.config.watchdog_timeout``: every frame
  addressed to an axis feeds it; an armed axis that goes unfed for longer
  drops to IDLE with ``WATCHDOG_TIMER_EXPIRED``.

Simplifications: the input mode is stored but every mode acts as passthrough
(the plant's own acceleration limit stands for VEL_RAMP); torque feed-forward
is ignored; the velocity estimate is the plant's true wheel speed.

The plant is stepped on a drift-free monotonic schedule with the measured
``dt``. Fault injection: :meth:`~SimulatedOdriveRover.inject_axis_fault`,
:meth:`~SimulatedOdriveRover.inject_stall`,
:meth:`~SimulatedOdriveRover.inject_silent`,
:meth:`~SimulatedOdriveRover.inject_idle`,
:meth:`~SimulatedOdriveRover.inject_reboot`,
:meth:`~SimulatedOdriveRover.inject_bad_frames`, or ``--fault KIND@SECONDS``
on the command line.

Run it as a process: ``neurotrack sim --can-interface socketcan
--can-channel vcan0 --fault silent-left@5``. The node ids, direction signs and
gear ratio must match the daemon's configuration.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import can
import cantools

from service.tracking.types import Pose2D, WheelSpeeds
from sim.plant import DiffDrivePlant, PlantParams

logger = logging.getLogger(__name__)

DEFAULT_DBC_PATH = Path(__file__).resolve().parents[2] / "config" / "odrive_cansimple.dbc"

# CANSimple command ids (firmware 0.6), the DBC frame ids of node 0.
CMD_HEARTBEAT = 0x01
CMD_GET_ERROR = 0x03
CMD_SET_AXIS_STATE = 0x07
CMD_GET_ENCODER_ESTIMATES = 0x09
CMD_SET_CONTROLLER_MODE = 0x0B
CMD_SET_INPUT_VEL = 0x0D
CMD_CLEAR_ERRORS = 0x18
#: A command id no CANSimple message uses: what an unknown frame looks like.
CMD_UNUSED = 0x1E

AXIS_STATE_IDLE = 1
AXIS_STATE_CLOSED_LOOP_CONTROL = 8
CONTROL_MODE_VELOCITY = 2
CONTROL_MODE_POSITION = 3
INPUT_MODE_PASSTHROUGH = 1
PROCEDURE_RESULT_SUCCESS = 0
PROCEDURE_RESULT_INVALID_STATE = 13

#: ``ODrive.Error`` bits.
ERROR_DRV_FAULT = 0x20
ERROR_WATCHDOG_TIMER_EXPIRED = 0x0100_0000

#: SocketCAN error class "controller problem" with data[1] "rx warning level".
_CAN_ERR_CRTL = 0x004
_CAN_ERR_CRTL_RX_WARNING = 0x04

SIDES = ("left", "right")
FAULT_KINDS = ("axis", "stall", "silent", "idle", "reboot", "bad-frames")

#: A node id that is not one of the rover's, for the "rogue node" bad frames.
ROGUE_NODE_ID = 0x3E


@dataclass(frozen=True, slots=True)
class FaultSpec:
    """A fault to inject ``at_s`` seconds after the simulator starts."""

    kind: str
    side: str | None
    at_s: float
    count: int = 10

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"fault kind must be one of {FAULT_KINDS}, got {self.kind!r}")
        if self.kind == "bad-frames":
            if self.side is not None:
                raise ValueError("fault 'bad-frames' takes no side")
            if self.count < 1:
                raise ValueError(f"fault 'bad-frames' needs a count >= 1, got {self.count}")
        elif self.side not in SIDES:
            raise ValueError(f"fault {self.kind!r} needs a side (left or right), got {self.side!r}")
        if not (math.isfinite(self.at_s) and self.at_s >= 0.0):
            raise ValueError(f"fault time must be >= 0 s, got {self.at_s!r}")


def parse_fault(text: str) -> FaultSpec:
    """Parse ``KIND-SIDE@SECONDS`` or ``bad-frames[:COUNT]@SECONDS``.

    Examples: ``axis-left@5.0``, ``stall-right@2``, ``silent-left@4``, ``idle-right@3``, ``reboot-left@6``,
    ``bad-frames@1``, ``bad-frames:50@1.5``.
    """
    what, sep, when = text.partition("@")
    if not sep:
        raise ValueError(f"fault {text!r}: expected KIND-SIDE@SECONDS, e.g. axis-left@5.0")
    try:
        at_s = float(when)
    except ValueError:
        raise ValueError(f"fault {text!r}: {when!r} is not a time in seconds") from None
    if what.startswith("bad-frames"):
        rest = what[len("bad-frames"):]
        count = 10
        if rest:
            if not rest.startswith(":"):
                raise ValueError(f"fault {text!r}: expected bad-frames:COUNT@SECONDS")
            try:
                count = int(rest[1:])
            except ValueError:
                raise ValueError(f"fault {text!r}: {rest[1:]!r} is not a frame count") from None
        return FaultSpec(kind="bad-frames", side=None, at_s=at_s, count=count)
    kind, dash, side = what.rpartition("-")
    if not dash:
        raise ValueError(f"fault {text!r}: expected KIND-SIDE@SECONDS with KIND in {FAULT_KINDS[:5]}")
    return FaultSpec(kind=kind, side=side, at_s=at_s)


@dataclass(frozen=True, slots=True)
class OdriveSimOptions:
    """Everything the simulated rover needs; the defaults match an ideal plant."""

    can_interface: str = "virtual"
    can_channel: str = "neurotrack"
    can_bitrate: int | None = None
    dbc_path: Path = DEFAULT_DBC_PATH
    left_node_id: int = 0
    right_node_id: int = 1
    #: Sign that makes positive motor turns/s drive the rover forward on that wheel.
    left_direction: int = 1
    right_direction: int = -1
    #: Motor turns per wheel turn.
    gear_ratio: float = 1.0
    heartbeat_rate_hz: float = 10.0
    encoder_rate_hz: float = 100.0
    plant_rate_hz: float = 500.0
    #: ``axis.config.watchdog_timeout``; 0 disables the watchdog.
    watchdog_timeout_s: float = 0.5
    plant: PlantParams = field(default_factory=PlantParams)
    initial_pose: Pose2D = field(default_factory=lambda: Pose2D(0.0, 0.0, 0.0))
    faults: tuple[FaultSpec, ...] = ()
    #: Log the true pose this often (0: never).
    status_interval_s: float = 0.0

    def __post_init__(self) -> None:
        for label, node in (("left_node_id", self.left_node_id), ("right_node_id", self.right_node_id)):
            if not 0 <= node <= 0x3F:
                raise ValueError(f"{label} must be 0..63, got {node}")
        if self.left_node_id == self.right_node_id:
            raise ValueError(f"left and right node ids are both {self.left_node_id}")
        for label, sign in (("left_direction", self.left_direction), ("right_direction", self.right_direction)):
            if sign not in (1, -1):
                raise ValueError(f"{label} must be +1 or -1, got {sign}")
        for label, value in (("gear_ratio", self.gear_ratio), ("heartbeat_rate_hz", self.heartbeat_rate_hz),
                             ("encoder_rate_hz", self.encoder_rate_hz), ("plant_rate_hz", self.plant_rate_hz)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{label} must be > 0, got {value!r}")
        if not (math.isfinite(self.watchdog_timeout_s) and self.watchdog_timeout_s >= 0.0):
            raise ValueError(f"watchdog_timeout_s must be >= 0, got {self.watchdog_timeout_s!r}")


@dataclass(slots=True)
class _EmulatedAxis:
    side: str
    node_id: int
    direction: int
    state: int = AXIS_STATE_IDLE
    error: int = 0
    disarm_reason: int = 0
    procedure_result: int = PROCEDURE_RESULT_SUCCESS
    control_mode: int = CONTROL_MODE_POSITION
    input_mode: int = INPUT_MODE_PASSTHROUGH
    input_vel_turns_per_s: float = 0.0
    last_feed_monotonic_s: float = 0.0
    silent: bool = False
    #: Error bits whose cause is still present: Clear_Errors cannot clear them.
    persistent_error: int = 0
    #: Subtracted from the wheel position the encoder reports (a reboot restarts the count at 0).
    encoder_offset_rad: float = 0.0

    def disarm(self, error_bits: int) -> None:
        self.error |= error_bits
        self.disarm_reason |= error_bits
        self.state = AXIS_STATE_IDLE
        self.input_vel_turns_per_s = 0.0


def _arbitration_id(node_id: int, cmd_id: int) -> int:
    return (node_id << 5) | cmd_id


class SimulatedOdriveRover:
    """Two emulated ODrive axes on a CAN bus, driving :class:`DiffDrivePlant`.

    ``async with SimulatedOdriveRover(options) as rover: await rover.run()``
    runs until cancelled. ``rover.plant`` is the true state.
    """

    def __init__(self, options: OdriveSimOptions) -> None:
        self.options = options
        self.plant = DiffDrivePlant(options.plant, options.initial_pose)
        self._axes: dict[str, _EmulatedAxis] = {
            "left": _EmulatedAxis("left", options.left_node_id, options.left_direction),
            "right": _EmulatedAxis("right", options.right_node_id, options.right_direction),
        }
        self._by_node = {axis.node_id: axis for axis in self._axes.values()}
        self._db: Any = None
        self._bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None
        self._notifier_threaded = False
        self._reader: can.AsyncBufferedReader | None = None
        self._started_monotonic_s: float | None = None
        self._counters: dict[str, int] = dict.fromkeys(
            ("rx", "tx", "tx_failed", "ignored", "malformed", "plant_steps", "overruns", "watchdog_trips"), 0)

    # ------------------------------------------------------------ lifecycle
    async def __aenter__(self) -> Self:
        await self.open()
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                        tb: TracebackType | None) -> None:
        await self.close()

    async def open(self) -> None:
        if self._bus is not None:
            return
        options = self.options
        self._db = await asyncio.to_thread(
            cantools.database.load_file, str(options.dbc_path), database_format="dbc", strict=True)
        kwargs: dict[str, Any] = {
            "interface": options.can_interface,
            "channel": options.can_channel,
            "can_filters": [{"can_id": node << 5, "can_mask": 0x7E0, "extended": False} for node in self._by_node],
        }
        if options.can_bitrate is not None:
            kwargs["bitrate"] = options.can_bitrate
        if options.can_interface == "virtual":
            # Frames keep the time they were made (see _send_message), as a real axis's frame
            # reaches the wire right after it measured; socketcan stamps at reception anyway.
            kwargs["preserve_timestamps"] = True
        self._bus = bus = await asyncio.to_thread(lambda: can.Bus(**kwargs))
        self._reader = can.AsyncBufferedReader()
        try:
            self._notifier_threaded = int(bus.fileno()) < 0
        except NotImplementedError:
            self._notifier_threaded = True
        self._notifier = can.Notifier(bus, [self._reader], timeout=0.1, loop=asyncio.get_running_loop())
        now = time.monotonic()
        for axis in self._axes.values():
            axis.last_feed_monotonic_s = now
        logger.info("simulated ODrive rover on %s/%s: left node %d (direction %+d), right node %d (direction %+d), "
                    "gear %.4g, watchdog %.3g s", options.can_interface, options.can_channel,
                    options.left_node_id, options.left_direction, options.right_node_id, options.right_direction,
                    options.gear_ratio, options.watchdog_timeout_s)

    async def close(self) -> None:
        notifier, bus = self._notifier, self._bus
        self._notifier = None
        self._bus = None
        self._reader = None
        if notifier is not None:
            if self._notifier_threaded:
                await asyncio.to_thread(notifier.stop, 1.0)
            else:
                notifier.stop()
        if bus is not None:
            await asyncio.to_thread(bus.shutdown)
            logger.info("simulated ODrive rover stopped; counters %s", self._counters)

    async def run(self) -> None:
        """Receive commands, step the plant, send the cyclic frames, inject faults; until cancelled."""
        if self._bus is None:
            raise RuntimeError("SimulatedOdriveRover.run() before open()")
        self._started_monotonic_s = time.monotonic()
        async with asyncio.TaskGroup() as group:
            group.create_task(self._receive_loop(), name="odrive-sim-rx")
            group.create_task(self._plant_loop(), name="odrive-sim-plant")
            for spec in self.options.faults:
                group.create_task(self._inject_at(spec), name=f"odrive-sim-fault-{spec.kind}")

    # ---------------------------------------------------------------- state
    def axis_state(self, side: str) -> tuple[int, int]:
        """``(state, error bits)`` of one emulated axis."""
        axis = self._axes[side]
        return axis.state, axis.error

    def counters(self) -> Mapping[str, int]:
        return dict(self._counters)

    # ------------------------------------------------------- fault injection
    def inject_axis_fault(self, side: str, error_bits: int = ERROR_DRV_FAULT, persistent: bool = False) -> None:
        """The axis reports ``error_bits`` and drops to IDLE (as after a gate-driver fault).

        A ``persistent`` fault keeps its cause: ``Clear_Errors`` does not clear it.
        """
        axis = self._axes[side]
        axis.disarm(error_bits)
        if persistent:
            axis.persistent_error |= error_bits
        logger.warning("sim: injected %saxis error 0x%08X on node %d (%s)", "persistent " if persistent else "",
                       error_bits, axis.node_id, side)

    def inject_reboot(self, side: str, boot_s: float = 1.0) -> None:
        """The axis reboots: silent for ``boot_s``, then back IDLE, without errors, its position count at 0."""
        axis = self._axes[side]
        index = SIDES.index(side)
        axis.encoder_offset_rad = self.plant.measured_wheel_positions_rad()[index]
        axis.state = AXIS_STATE_IDLE
        axis.error = axis.disarm_reason = axis.persistent_error = 0
        axis.control_mode = CONTROL_MODE_POSITION
        axis.input_mode = INPUT_MODE_PASSTHROUGH
        axis.input_vel_turns_per_s = 0.0
        axis.silent = True
        asyncio.get_running_loop().call_later(boot_s, setattr, axis, "silent", False)
        logger.warning("sim: node %d (%s) reboots (%.2f s)", axis.node_id, side, boot_s)

    def inject_idle(self, side: str) -> None:
        """The axis drops to IDLE without an error (as when someone idles it over USB)."""
        axis = self._axes[side]
        axis.state = AXIS_STATE_IDLE
        axis.input_vel_turns_per_s = 0.0
        logger.warning("sim: node %d (%s) idled without an error", axis.node_id, side)

    def inject_stall(self, side: str, stalled: bool = True) -> None:
        """The wheel is stuck (or freed): it does not turn whatever it is told."""
        if side == "left":
            self.plant.stalled_left = stalled
        else:
            self.plant.stalled_right = stalled
        logger.warning("sim: %s wheel %s", side, "stalled" if stalled else "freed")

    def inject_silent(self, side: str, silent: bool = True) -> None:
        """The node stops sending anything and hears nothing (a dead transceiver).

        The axis itself keeps running, so its watchdog disarms it when armed.
        """
        self._axes[side].silent = silent
        logger.warning("sim: node %d (%s) %s", self._axes[side].node_id, side, "silent" if silent else "talking")

    def inject_bad_frames(self, count: int) -> dict[str, int]:
        """Send ``count`` rounds of bad frames; return how many of each kind went out.

        Kinds: a heartbeat with the wrong DLC, encoder estimates with NaN, an
        unused command id on a rover node, a frame from a rogue node, and a
        controller error frame (where the interface lets one be sent).
        """
        sent = dict.fromkeys(("wrong_dlc", "nan", "unknown_cmd", "rogue_node", "error_frame"), 0)
        left = self._axes["left"].node_id
        right = self._axes["right"].node_id
        estimates = self._db.get_message_by_frame_id(CMD_GET_ENCODER_ESTIMATES)
        heartbeat = self._db.get_message_by_frame_id(CMD_HEARTBEAT)
        for _ in range(count):
            frames = {
                "wrong_dlc": can.Message(arbitration_id=_arbitration_id(left, CMD_HEARTBEAT),
                                         data=bytes([0, 0, 0]), is_extended_id=False),
                "nan": can.Message(arbitration_id=_arbitration_id(right, CMD_GET_ENCODER_ESTIMATES),
                                   data=estimates.encode({"Pos_Estimate": math.nan, "Vel_Estimate": 0.0}),
                                   is_extended_id=False),
                "unknown_cmd": can.Message(arbitration_id=_arbitration_id(left, CMD_UNUSED),
                                           data=bytes(8), is_extended_id=False),
                "rogue_node": can.Message(arbitration_id=_arbitration_id(ROGUE_NODE_ID, CMD_HEARTBEAT),
                                          data=heartbeat.encode({"Axis_Error": 0, "Axis_State": AXIS_STATE_IDLE,
                                                                 "Procedure_Result": 0,
                                                                 "Trajectory_Done_Flag": 0}),
                                          is_extended_id=False),
                "error_frame": can.Message(arbitration_id=_CAN_ERR_CRTL, is_error_frame=True, is_extended_id=False,
                                           data=bytes([0, _CAN_ERR_CRTL_RX_WARNING, 0, 0, 0, 0, 97, 0])),
            }
            for kind, msg in frames.items():
                if self._send(msg):
                    sent[kind] += 1
        logger.warning("sim: sent bad frames %s", sent)
        return sent

    async def _inject_at(self, spec: FaultSpec) -> None:
        start = self._started_monotonic_s or time.monotonic()
        await asyncio.sleep(max(0.0, start + spec.at_s - time.monotonic()))
        if spec.kind == "axis":
            assert spec.side is not None
            self.inject_axis_fault(spec.side)
        elif spec.kind == "stall":
            assert spec.side is not None
            self.inject_stall(spec.side)
        elif spec.kind == "silent":
            assert spec.side is not None
            self.inject_silent(spec.side)
        elif spec.kind == "idle":
            assert spec.side is not None
            self.inject_idle(spec.side)
        elif spec.kind == "reboot":
            assert spec.side is not None
            self.inject_reboot(spec.side)
        else:
            self.inject_bad_frames(spec.count)

    # ------------------------------------------------------------- transmit
    def _send(self, msg: can.Message) -> bool:
        bus = self._bus
        if bus is None:
            return False
        if not msg.timestamp:
            msg.timestamp = time.time()
        try:
            bus.send(msg, timeout=0.0)
        except (can.CanError, OSError) as exc:
            self._counters["tx_failed"] += 1
            logger.debug("sim: send of %s failed: %s", msg, exc)
            return False
        self._counters["tx"] += 1
        return True

    def _send_message(self, axis: _EmulatedAxis, cmd_id: int, signals: Mapping[str, float],
                      measured_wall_s: float | None = None) -> None:
        """Send one frame; on the virtual bus it carries ``measured_wall_s`` (default: now) as its time."""
        if axis.silent:
            return
        message = self._db.get_message_by_frame_id(cmd_id)
        data = message.encode(dict(signals), strict=True)
        self._send(can.Message(timestamp=measured_wall_s or time.time(),
                               arbitration_id=_arbitration_id(axis.node_id, cmd_id), data=data,
                               is_extended_id=False))

    def _send_heartbeat(self, axis: _EmulatedAxis) -> None:
        self._send_message(axis, CMD_HEARTBEAT, {
            "Axis_Error": axis.error,
            "Axis_State": axis.state,
            "Procedure_Result": axis.procedure_result,
            "Trajectory_Done_Flag": 0,
        })

    def _send_error_status(self, axis: _EmulatedAxis) -> None:
        self._send_message(axis, CMD_GET_ERROR, {"Active_Errors": axis.error, "Disarm_Reason": axis.disarm_reason})

    def _send_estimates(self, axis: _EmulatedAxis, wheel_pos_rad: float, wheel_vel_radps: float,
                        measured_wall_s: float) -> None:
        to_motor_turns = self.options.gear_ratio * axis.direction / (2.0 * math.pi)
        self._send_message(axis, CMD_GET_ENCODER_ESTIMATES, {
            "Pos_Estimate": wheel_pos_rad * to_motor_turns,
            "Vel_Estimate": wheel_vel_radps * to_motor_turns,
        }, measured_wall_s)

    # -------------------------------------------------------------- receive
    async def _receive_loop(self) -> None:
        reader = self._reader
        assert reader is not None
        while True:
            msg = await reader.get_message()
            self._counters["rx"] += 1
            try:
                self._on_frame(msg)
            except Exception:
                self._counters["malformed"] += 1
                logger.exception("sim: frame %s could not be handled", msg)

    def _on_frame(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_extended_id:
            self._counters["ignored"] += 1
            return
        node_id, cmd_id = msg.arbitration_id >> 5, msg.arbitration_id & 0x1F
        axis = self._by_node.get(node_id)
        if axis is None or axis.silent:
            self._counters["ignored"] += 1
            return
        if msg.is_remote_frame:
            if cmd_id == CMD_GET_ERROR:
                self._send_error_status(axis)
            elif cmd_id == CMD_HEARTBEAT:
                self._send_heartbeat(axis)
            return
        try:
            message = self._db.get_message_by_frame_id(cmd_id)
        except KeyError:
            self._counters["ignored"] += 1
            return
        data = bytes(msg.data)
        if len(data) != message.length:
            self._counters["malformed"] += 1
            logger.warning("sim: node %d: %s with %d bytes ignored", node_id, message.name, len(data))
            return
        signals = message.decode(data, decode_choices=False)
        axis.last_feed_monotonic_s = time.monotonic()
        if cmd_id == CMD_SET_AXIS_STATE:
            self._request_state(axis, int(signals["Axis_Requested_State"]))
        elif cmd_id == CMD_SET_CONTROLLER_MODE:
            axis.control_mode = int(signals["Control_Mode"])
            axis.input_mode = int(signals["Input_Mode"])
        elif cmd_id == CMD_SET_INPUT_VEL:
            value = float(signals["Input_Vel"])
            if math.isfinite(value):
                axis.input_vel_turns_per_s = value
            else:
                self._counters["malformed"] += 1
        elif cmd_id == CMD_CLEAR_ERRORS:
            if axis.error:
                logger.info("sim: node %d (%s): errors 0x%08X cleared", axis.node_id, axis.side, axis.error)
            axis.error = axis.persistent_error
            axis.disarm_reason = axis.persistent_error
            axis.procedure_result = PROCEDURE_RESULT_SUCCESS
        else:
            self._counters["ignored"] += 1

    def _request_state(self, axis: _EmulatedAxis, requested: int) -> None:
        if requested == AXIS_STATE_CLOSED_LOOP_CONTROL:
            if axis.error:
                axis.procedure_result = PROCEDURE_RESULT_INVALID_STATE
                logger.info("sim: node %d (%s): closed loop refused, error 0x%08X", axis.node_id, axis.side,
                            axis.error)
                return
            if axis.state != AXIS_STATE_CLOSED_LOOP_CONTROL:
                axis.input_vel_turns_per_s = 0.0
            axis.state = AXIS_STATE_CLOSED_LOOP_CONTROL
            axis.procedure_result = PROCEDURE_RESULT_SUCCESS
        elif requested == AXIS_STATE_IDLE:
            axis.state = AXIS_STATE_IDLE
            axis.input_vel_turns_per_s = 0.0
        else:
            axis.procedure_result = PROCEDURE_RESULT_INVALID_STATE
            logger.info("sim: node %d (%s): state %d not emulated", axis.node_id, axis.side, requested)

    # ---------------------------------------------------------------- plant
    def _wheel_command_radps(self, axis: _EmulatedAxis) -> float:
        if axis.state != AXIS_STATE_CLOSED_LOOP_CONTROL or axis.control_mode != CONTROL_MODE_VELOCITY:
            return 0.0
        return axis.input_vel_turns_per_s * axis.direction / self.options.gear_ratio * 2.0 * math.pi

    def _check_watchdogs(self, now: float) -> None:
        timeout_s = self.options.watchdog_timeout_s
        if timeout_s <= 0.0:
            return
        for axis in self._axes.values():
            if axis.state == AXIS_STATE_CLOSED_LOOP_CONTROL and now - axis.last_feed_monotonic_s > timeout_s:
                axis.disarm(ERROR_WATCHDOG_TIMER_EXPIRED)
                self._counters["watchdog_trips"] += 1
                logger.warning("sim: node %d (%s): watchdog expired (%.3f s without a command), axis idle",
                               axis.node_id, axis.side, now - axis.last_feed_monotonic_s)

    async def _plant_loop(self) -> None:
        options = self.options
        period_s = 1.0 / options.plant_rate_hz
        encoder_period_s = 1.0 / options.encoder_rate_hz
        heartbeat_period_s = 1.0 / options.heartbeat_rate_hz
        last = time.monotonic()
        next_tick = last
        next_encoder = last
        next_heartbeat = last
        next_status = last
        left, right = self._axes["left"], self._axes["right"]
        while True:
            next_tick += period_s
            delay = next_tick - time.monotonic()
            if delay > 0.0:
                await asyncio.sleep(delay)
            else:
                self._counters["overruns"] += 1
                if -delay > 10.0 * period_s:
                    next_tick = time.monotonic()  # far behind: do not try to catch up step by step
                await asyncio.sleep(0)
            now = time.monotonic()
            dt_s = now - last
            last = now
            self._check_watchdogs(now)
            self.plant.set_command(WheelSpeeds(self._wheel_command_radps(left), self._wheel_command_radps(right)))
            if dt_s > 0.0:
                self.plant.step(dt_s)
                self._counters["plant_steps"] += 1
            if now >= next_encoder:
                measured_wall_s = time.time()
                pos_left, pos_right = self.plant.measured_wheel_positions_rad()
                speeds = self.plant.wheel_speeds
                self._send_estimates(left, pos_left - left.encoder_offset_rad, speeds.left_radps, measured_wall_s)
                self._send_estimates(right, pos_right - right.encoder_offset_rad, speeds.right_radps,
                                     measured_wall_s)
                next_encoder = max(next_encoder + encoder_period_s, now)
            if now >= next_heartbeat:
                self._send_heartbeat(left)
                self._send_heartbeat(right)
                next_heartbeat = max(next_heartbeat + heartbeat_period_s, now)
            if options.status_interval_s > 0.0 and now >= next_status:
                pose = self.plant.pose
                logger.info("sim: true pose x=%.4f m y=%.4f m theta=%.4f rad; wheels %.3f/%.3f rad/s; "
                            "states %d/%d", pose.x_m, pose.y_m, pose.theta_rad, self.plant.wheel_speeds.left_radps,
                            self.plant.wheel_speeds.right_radps, left.state, right.state)
                next_status = max(next_status + options.status_interval_s, now)


# ------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the simulator's options to ``parser`` (the ``neurotrack sim`` verb uses this)."""
    d = OdriveSimOptions()
    p = d.plant
    bus = parser.add_argument_group("CAN bus")
    bus.add_argument("--can-interface", default=d.can_interface,
                     help="python-can interface: socketcan, virtual, ... (default %(default)s)")
    bus.add_argument("--can-channel", default=d.can_channel, help="e.g. vcan0 or can0 (default %(default)s)")
    bus.add_argument("--can-bitrate", type=int, default=None, help="bit rate where the interface sets it")
    bus.add_argument("--dbc", type=Path, default=d.dbc_path, help="CANSimple DBC file (default %(default)s)")
    axes = parser.add_argument_group("ODrive axes (must match the daemon's config)")
    axes.add_argument("--left-node-id", type=int, default=d.left_node_id)
    axes.add_argument("--right-node-id", type=int, default=d.right_node_id)
    axes.add_argument("--left-direction", type=int, choices=(1, -1), default=d.left_direction,
                      help="sign making positive motor turns/s drive forward (default %(default)s)")
    axes.add_argument("--right-direction", type=int, choices=(1, -1), default=d.right_direction)
    axes.add_argument("--gear-ratio", type=float, default=d.gear_ratio, help="motor turns per wheel turn")
    axes.add_argument("--heartbeat-rate-hz", type=float, default=d.heartbeat_rate_hz)
    axes.add_argument("--encoder-rate-hz", type=float, default=d.encoder_rate_hz)
    axes.add_argument("--watchdog-timeout-s", type=float, default=d.watchdog_timeout_s,
                      help="axis.config.watchdog_timeout; 0 disables (default %(default)s)")
    plant = parser.add_argument_group("plant")
    plant.add_argument("--plant-rate-hz", type=float, default=d.plant_rate_hz)
    plant.add_argument("--wheel-radius-m", type=float, default=p.wheel_radius_m)
    plant.add_argument("--track-width-m", type=float, default=p.track_width_m)
    plant.add_argument("--motor-time-constant-s", type=float, default=p.motor_time_constant_s)
    plant.add_argument("--max-wheel-speed-radps", type=float, default=p.max_wheel_speed_radps)
    plant.add_argument("--max-wheel-accel-radps2", type=float, default=p.max_wheel_accel_radps2)
    plant.add_argument("--slip-fraction", type=float, default=p.slip_fraction)
    plant.add_argument("--slip-std", type=float, default=p.slip_std)
    plant.add_argument("--encoder-counts-per-rev", type=int, default=p.encoder_counts_per_rev)
    plant.add_argument("--encoder-noise-rad", type=float, default=p.encoder_noise_rad)
    plant.add_argument("--seed", type=int, default=p.seed)
    plant.add_argument("--initial-x-m", type=float, default=0.0)
    plant.add_argument("--initial-y-m", type=float, default=0.0)
    plant.add_argument("--initial-theta-rad", type=float, default=0.0)
    run = parser.add_argument_group("faults and status")
    run.add_argument("--fault", action="append", default=[], metavar="KIND-SIDE@SECONDS",
                     help="inject a fault after a delay: axis-left@5, stall-right@2, silent-left@4, idle-right@3, "
                          "reboot-left@6, "
                          "bad-frames[:COUNT]@1 (repeatable)")
    run.add_argument("--status-interval-s", type=float, default=0.0, help="log the true pose this often")


def options_from_args(args: argparse.Namespace) -> OdriveSimOptions:
    """Build the options from parsed arguments; raise ValueError naming a bad value."""
    plant = PlantParams(
        wheel_radius_m=args.wheel_radius_m,
        track_width_m=args.track_width_m,
        motor_time_constant_s=args.motor_time_constant_s,
        max_wheel_speed_radps=args.max_wheel_speed_radps,
        max_wheel_accel_radps2=args.max_wheel_accel_radps2,
        slip_fraction=args.slip_fraction,
        slip_std=args.slip_std,
        encoder_counts_per_rev=args.encoder_counts_per_rev,
        encoder_noise_rad=args.encoder_noise_rad,
        seed=args.seed,
    )
    return OdriveSimOptions(
        can_interface=args.can_interface,
        can_channel=args.can_channel,
        can_bitrate=args.can_bitrate,
        dbc_path=args.dbc,
        left_node_id=args.left_node_id,
        right_node_id=args.right_node_id,
        left_direction=args.left_direction,
        right_direction=args.right_direction,
        gear_ratio=args.gear_ratio,
        heartbeat_rate_hz=args.heartbeat_rate_hz,
        encoder_rate_hz=args.encoder_rate_hz,
        plant_rate_hz=args.plant_rate_hz,
        watchdog_timeout_s=args.watchdog_timeout_s,
        plant=plant,
        initial_pose=Pose2D(args.initial_x_m, args.initial_y_m, args.initial_theta_rad),
        faults=tuple(parse_fault(text) for text in args.fault),
        status_interval_s=args.status_interval_s,
    )


async def serve(options: OdriveSimOptions) -> None:
    """Run the simulated ODrive rover until cancelled (the ``neurotrack sim`` verb calls this)."""
    async with SimulatedOdriveRover(options) as rover:
        await rover.run()
