"""Names and types shared by the MAVLink modules: the message type, topics, enum names."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

#: A decoded pymavlink message (``MAVLink_message``); typed loosely because
#: pymavlink's generated classes are not typed for mypy.
MavMessage = Any
#: ``callback(message, receive_monotonic_s)``; called on the event loop, must not block.
MessageCallback = Callable[[MavMessage, float], None]

TOPIC_RX = "/mavlink/rx"
TOPIC_TX = "/mavlink/tx"


def command_name(command: int) -> str:
    """``MAV_CMD_...`` for a command id, or the number."""
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else f"MAV_CMD {command}"


def result_name(result: int) -> str:
    """``MAV_RESULT_...`` for a result code, or the number."""
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"MAV_RESULT {result}"
