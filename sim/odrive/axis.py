"""One emulated ODrive axis: its state machine, as a real axis on firmware 0.6 behaves.

- ``Set_Axis_State``: IDLE and CLOSED_LOOP_CONTROL; closed loop is refused
  while the axis has an error (``procedure_result`` INVALID_STATE);
- ``Set_Controller_Mode`` is stored; ``Set_Input_Vel`` is obeyed only in closed
  loop with velocity control (otherwise the wheel is told 0);
- ``Clear_Errors`` clears what has no lasting cause and does not re-arm;
- the velocity watchdog (``axis.config.watchdog_timeout``): every frame
  addressed to the axis feeds it; an armed axis unfed for longer drops to IDLE
  with ``WATCHDOG_TIMER_EXPIRED``.

No I/O here: :class:`~sim.odrive.rover.SimulatedOdriveRover` decodes frames
and hands the signals to :meth:`EmulatedAxis.on_command`.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass

# The CANSimple command ids are the driver's (one definition of the protocol for both sides).
from drivers.odrive.protocol import (
    CMD_CLEAR_ERRORS,
    CMD_SET_AXIS_STATE,
    CMD_SET_CONTROLLER_MODE,
    CMD_SET_INPUT_VEL,
)

logger = logging.getLogger(__name__)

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

SIDES = ("left", "right")


def arbitration_id(node_id: int, cmd_id: int) -> int:
    return (node_id << 5) | cmd_id


@dataclass(slots=True)
class EmulatedAxis:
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

    def reboot(self, encoder_offset_rad: float) -> None:
        """Back from a reboot: IDLE, no errors, default modes, its position count restarted."""
        self.encoder_offset_rad = encoder_offset_rad
        self.state = AXIS_STATE_IDLE
        self.error = self.disarm_reason = self.persistent_error = 0
        self.control_mode = CONTROL_MODE_POSITION
        self.input_mode = INPUT_MODE_PASSTHROUGH
        self.input_vel_turns_per_s = 0.0

    def on_command(self, cmd_id: int, signals: Mapping[str, float], now_monotonic_s: float) -> bool:
        """Obey one decoded command frame; False if this axis does not know the command
        or a value is unusable (the caller counts it)."""
        self.last_feed_monotonic_s = now_monotonic_s
        if cmd_id == CMD_SET_AXIS_STATE:
            self.request_state(int(signals["Axis_Requested_State"]))
        elif cmd_id == CMD_SET_CONTROLLER_MODE:
            self.control_mode = int(signals["Control_Mode"])
            self.input_mode = int(signals["Input_Mode"])
        elif cmd_id == CMD_SET_INPUT_VEL:
            value = float(signals["Input_Vel"])
            if not math.isfinite(value):
                return False
            self.input_vel_turns_per_s = value
        elif cmd_id == CMD_CLEAR_ERRORS:
            if self.error:
                logger.info("sim: node %d (%s): errors 0x%08X cleared", self.node_id, self.side, self.error)
            self.error = self.persistent_error
            self.disarm_reason = self.persistent_error
            self.procedure_result = PROCEDURE_RESULT_SUCCESS
        else:
            return False
        return True

    def request_state(self, requested: int) -> None:
        if requested == AXIS_STATE_CLOSED_LOOP_CONTROL:
            if self.error:
                self.procedure_result = PROCEDURE_RESULT_INVALID_STATE
                logger.info("sim: node %d (%s): closed loop refused, error 0x%08X", self.node_id, self.side,
                            self.error)
                return
            if self.state != AXIS_STATE_CLOSED_LOOP_CONTROL:
                self.input_vel_turns_per_s = 0.0
            self.state = AXIS_STATE_CLOSED_LOOP_CONTROL
            self.procedure_result = PROCEDURE_RESULT_SUCCESS
        elif requested == AXIS_STATE_IDLE:
            self.state = AXIS_STATE_IDLE
            self.input_vel_turns_per_s = 0.0
        else:
            self.procedure_result = PROCEDURE_RESULT_INVALID_STATE
            logger.info("sim: node %d (%s): state %d not emulated", self.node_id, self.side, requested)

    def wheel_command_radps(self, gear_ratio: float) -> float:
        """What the axis tells its wheel: the input velocity in closed loop, else 0 (it coasts)."""
        if self.state != AXIS_STATE_CLOSED_LOOP_CONTROL or self.control_mode != CONTROL_MODE_VELOCITY:
            return 0.0
        return self.input_vel_turns_per_s * self.direction / gear_ratio * 2.0 * math.pi

    def check_watchdog(self, now_monotonic_s: float, timeout_s: float) -> bool:
        """Disarm an armed axis unfed for longer than ``timeout_s`` (0: no watchdog); True if it tripped."""
        if timeout_s <= 0.0 or self.state != AXIS_STATE_CLOSED_LOOP_CONTROL:
            return False
        unfed_s = now_monotonic_s - self.last_feed_monotonic_s
        if unfed_s <= timeout_s:
            return False
        self.disarm(ERROR_WATCHDOG_TIMER_EXPIRED)
        logger.warning("sim: node %d (%s): watchdog expired (%.3f s without a command), axis idle",
                       self.node_id, self.side, unfed_s)
        return True
