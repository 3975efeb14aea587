"""The simulated ODrive rover: two emulated CANSimple axes with the diff-drive plant behind them.

:class:`SimulatedOdriveRover` is the bus face: it sits on any python-can bus
(``virtual`` in-process, ``socketcan``/``vcan0`` as its own process), decodes
the frames addressed to its two :class:`~sim.odrive.axis.EmulatedAxis` with
the project's DBC, and sends what real axes send:

- a cyclic ``Heartbeat`` (axis error, state, procedure result) and cyclic
  ``Get_Encoder_Estimates`` (motor turns and turns/s, from the plant's measured
  wheel positions times the gear ratio and the direction sign);
- answers to remote requests (RTR) for ``Get_Error`` and ``Heartbeat``.

What an axis does with a command is :mod:`sim.odrive.axis`; what can go wrong
is :mod:`sim.odrive.faults` (``rover.faults``).

Simplifications: the input mode is stored but every mode acts as passthrough
(the plant's own acceleration limit stands for VEL_RAMP); torque feed-forward
is ignored; the velocity estimate is the plant's true wheel speed.

The plant is stepped on a drift-free monotonic schedule with the measured
``dt``.
"""

from __future__ import annotations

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

from drivers.odrive.protocol import CMD_GET_ENCODER_ESTIMATES, CMD_GET_ERROR, CMD_HEARTBEAT, CMD_SET_INPUT_VEL
from service.tracking.types import Pose2D, WheelSpeeds
from sim.odrive.axis import (
    EmulatedAxis,
    arbitration_id,
)
from sim.odrive.faults import FaultInjector, FaultSpec
from sim.plant import DiffDrivePlant, PlantParams

logger = logging.getLogger(__name__)

DEFAULT_DBC_PATH = Path(__file__).resolve().parents[2] / "config" / "odrive_cansimple.dbc"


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



class SimulatedOdriveRover:
    """Two emulated ODrive axes on a CAN bus, driving :class:`DiffDrivePlant`.

    ``async with SimulatedOdriveRover(options) as rover: await rover.run()``
    runs until cancelled. ``rover.plant`` is the true state.
    """

    def __init__(self, options: OdriveSimOptions) -> None:
        self.options = options
        self.plant = DiffDrivePlant(options.plant, options.initial_pose)
        self._axes: dict[str, EmulatedAxis] = {
            "left": EmulatedAxis("left", options.left_node_id, options.left_direction),
            "right": EmulatedAxis("right", options.right_node_id, options.right_direction),
        }
        #: Fault injection into these axes, the plant and the bus.
        self.faults = FaultInjector(self._axes, self.plant, self._send, lambda: self._db)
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
        self._started_monotonic_s = started = time.monotonic()
        async with asyncio.TaskGroup() as group:
            group.create_task(self._receive_loop(), name="odrive-sim-rx")
            group.create_task(self._plant_loop(), name="odrive-sim-plant")
            for spec in self.options.faults:
                group.create_task(self.faults.run_at(spec, started),
                                  name=f"odrive-sim-fault-{spec.kind}")

    # ---------------------------------------------------------------- state
    def axis_state(self, side: str) -> tuple[int, int]:
        """``(state, error bits)`` of one emulated axis."""
        axis = self._axes[side]
        return axis.state, axis.error

    def counters(self) -> Mapping[str, int]:
        return dict(self._counters)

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

    def _send_message(self, axis: EmulatedAxis, cmd_id: int, signals: Mapping[str, float],
                      measured_wall_s: float | None = None) -> None:
        """Send one frame; on the virtual bus it carries ``measured_wall_s`` (default: now) as its time."""
        if axis.silent:
            return
        message = self._db.get_message_by_frame_id(cmd_id)
        data = message.encode(dict(signals), strict=True)
        self._send(can.Message(timestamp=measured_wall_s or time.time(),
                               arbitration_id=arbitration_id(axis.node_id, cmd_id), data=data,
                               is_extended_id=False))

    def _send_heartbeat(self, axis: EmulatedAxis) -> None:
        self._send_message(axis, CMD_HEARTBEAT, {
            "Axis_Error": axis.error,
            "Axis_State": axis.state,
            "Procedure_Result": axis.procedure_result,
            "Trajectory_Done_Flag": 0,
        })

    def _send_error_status(self, axis: EmulatedAxis) -> None:
        self._send_message(axis, CMD_GET_ERROR, {"Active_Errors": axis.error, "Disarm_Reason": axis.disarm_reason})

    def _send_estimates(self, axis: EmulatedAxis, wheel_pos_rad: float, wheel_vel_radps: float,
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
        if not axis.on_command(cmd_id, signals, time.monotonic()):
            self._counters["malformed" if cmd_id == CMD_SET_INPUT_VEL else "ignored"] += 1

    # ---------------------------------------------------------------- plant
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
            for axis in (left, right):
                if axis.check_watchdog(now, options.watchdog_timeout_s):
                    self._counters["watchdog_trips"] += 1
            self.plant.set_command(WheelSpeeds(left.wheel_command_radps(options.gear_ratio),
                                                  right.wheel_command_radps(options.gear_ratio)))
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


