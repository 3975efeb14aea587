"""ODrive CANSimple (firmware 0.6) on the wire: command ids, axis enums, error bits, frame ids.

The 11-bit arbitration id is ``node_id << 5 | cmd_id``; payloads are described
by the project's DBC (``config/odrive_cansimple.dbc``, frame ids of node 0), see
:mod:`drivers.odrive.codec`. SocketCAN error frames (``linux/can/error.h``)
are decoded here too.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from typing import Any

import can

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
AXIS_TO_HOST = frozenset({CMD_HEARTBEAT, CMD_GET_ERROR, CMD_GET_ENCODER_ESTIMATES})
#: Frames a host sends to an axis: seeing one means another host commands our axes.
HOST_TO_AXIS = frozenset({CMD_SET_AXIS_STATE, CMD_SET_CONTROLLER_MODE, CMD_SET_INPUT_VEL, CMD_CLEAR_ERRORS})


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
KERNEL_FILTER_INTERFACES = frozenset({"socketcan"})

#: A commanded motor speed beyond this is a bug upstream, not a command (turns/s).
MAX_COMMAND_TURNS_PER_S = 1.0e4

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

