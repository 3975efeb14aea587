"""ODrive CANSimple (firmware 0.6) over python-can: wheel actuator and wheel odometry.

Split by role, as python-can splits an interface into its bus, its utilities
and its constants:

- :mod:`~drivers.odrive.protocol`: command ids, axis enums, error bits, frame ids;
- :mod:`~drivers.odrive.codec`: the project's DBC, node-aware (struct layouts compiled from it, cantools
  for the messages they cannot express);
- :mod:`~drivers.odrive.link`: :class:`OdriveCanLink`, the bus, its receive
  path, what the two axes last said, the counters;
- :mod:`~drivers.odrive.wheels`: :class:`OdriveWheels`, the actuator role;
- :mod:`~drivers.odrive.odometry`: :class:`WheelOdometry`, the pose-source role.
"""

from drivers.odrive.codec import CanSimpleCodec, FrameError
from drivers.odrive.link import AxisConfig, AxisSnapshot, EstimateListener, OdriveCanLink
from drivers.odrive.odometry import WheelOdometry
from drivers.odrive.protocol import (
    CMD_CLEAR_ERRORS,
    CMD_GET_ENCODER_ESTIMATES,
    CMD_GET_ERROR,
    CMD_HEARTBEAT,
    CMD_SET_AXIS_STATE,
    CMD_SET_CONTROLLER_MODE,
    CMD_SET_INPUT_VEL,
    NODE_ID_MAX,
    REQUIRED_MESSAGES,
    SIDES,
    WATCHDOG_TIMER_EXPIRED,
    AxisState,
    ControlMode,
    InputMode,
    arbitration_id,
    describe_error_frame,
    split_arbitration_id,
)
from drivers.odrive.wheels import OdriveWheels

__all__ = [
    "CMD_CLEAR_ERRORS",
    "CMD_GET_ENCODER_ESTIMATES",
    "CMD_GET_ERROR",
    "CMD_HEARTBEAT",
    "CMD_SET_AXIS_STATE",
    "CMD_SET_CONTROLLER_MODE",
    "CMD_SET_INPUT_VEL",
    "NODE_ID_MAX",
    "REQUIRED_MESSAGES",
    "SIDES",
    "WATCHDOG_TIMER_EXPIRED",
    "AxisConfig",
    "AxisSnapshot",
    "AxisState",
    "CanSimpleCodec",
    "ControlMode",
    "EstimateListener",
    "FrameError",
    "InputMode",
    "OdriveCanLink",
    "OdriveWheels",
    "WheelOdometry",
    "arbitration_id",
    "describe_error_frame",
    "split_arbitration_id",
]
