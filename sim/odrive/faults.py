"""Fault injection for the simulated ODrive rover: what can go wrong with a pair of axes.

Each fault is a method of :class:`FaultInjector` (``rover.faults``), or a
``--fault KIND@SECONDS`` on the command line (:func:`parse_fault`), run at
its time by :meth:`FaultInjector.run_at`.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import can

from drivers.odrive.protocol import CMD_GET_ENCODER_ESTIMATES, CMD_HEARTBEAT
from sim.odrive.axis import (
    AXIS_STATE_IDLE,
    CMD_UNUSED,
    ERROR_DRV_FAULT,
    SIDES,
    EmulatedAxis,
    arbitration_id,
)
from sim.plant import DiffDrivePlant

logger = logging.getLogger(__name__)

FAULT_KINDS = ("axis", "stall", "silent", "idle", "reboot", "bad-frames")

#: A node id that is not one of the rover's, for the "rogue node" bad frames.
ROGUE_NODE_ID = 0x3E

#: SocketCAN error class "controller problem" with data[1] "rx warning level".
_CAN_ERR_CRTL = 0x004
_CAN_ERR_CRTL_RX_WARNING = 0x04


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



class FaultInjector:
    """Injects faults into the emulated axes, the plant and the bus.

    ``send`` puts one frame on the bus (True if it went out); ``db`` is the
    loaded DBC (for well-formed frames with bad values).
    """

    def __init__(self, axes: Mapping[str, EmulatedAxis], plant: DiffDrivePlant,
                 send: Callable[[can.Message], bool], db: Callable[[], Any]) -> None:
        self._axes = axes
        self._plant = plant
        self._send = send
        self._db = db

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
        axis.reboot(self._plant.measured_wheel_positions_rad()[SIDES.index(side)])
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
            self._plant.stalled_left = stalled
        else:
            self._plant.stalled_right = stalled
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
        db = self._db()
        estimates = db.get_message_by_frame_id(CMD_GET_ENCODER_ESTIMATES)
        heartbeat = db.get_message_by_frame_id(CMD_HEARTBEAT)
        for _ in range(count):
            frames = {
                "wrong_dlc": can.Message(arbitration_id=arbitration_id(left, CMD_HEARTBEAT),
                                         data=bytes([0, 0, 0]), is_extended_id=False),
                "nan": can.Message(arbitration_id=arbitration_id(right, CMD_GET_ENCODER_ESTIMATES),
                                   data=estimates.encode({"Pos_Estimate": math.nan, "Vel_Estimate": 0.0}),
                                   is_extended_id=False),
                "unknown_cmd": can.Message(arbitration_id=arbitration_id(left, CMD_UNUSED),
                                           data=bytes(8), is_extended_id=False),
                "rogue_node": can.Message(arbitration_id=arbitration_id(ROGUE_NODE_ID, CMD_HEARTBEAT),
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

    def inject(self, spec: FaultSpec) -> None:
        if spec.kind == "bad-frames":
            self.inject_bad_frames(spec.count)
            return
        assert spec.side is not None
        by_kind: dict[str, Callable[[str], object]] = {
            "axis": self.inject_axis_fault,
            "stall": self.inject_stall,
            "silent": self.inject_silent,
            "idle": self.inject_idle,
            "reboot": self.inject_reboot,
        }
        by_kind[spec.kind](spec.side)

    async def run_at(self, spec: FaultSpec, started_monotonic_s: float) -> None:
        """Inject ``spec`` at its time after ``started_monotonic_s``."""
        await asyncio.sleep(max(0.0, started_monotonic_s + spec.at_s - time.monotonic()))
        self.inject(spec)
