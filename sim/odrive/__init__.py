"""The simulated ODrive rover: two emulated CANSimple axes with the diff-drive plant behind them.

- :mod:`~sim.odrive.axis`: one emulated axis's state machine and the CANSimple ids;
- :mod:`~sim.odrive.faults`: fault injection (``rover.faults``, ``--fault KIND@SECONDS``);
- :mod:`~sim.odrive.rover`: :class:`SimulatedOdriveRover`, the bus face and the plant loop;
- :mod:`~sim.odrive.cli`: the options of ``neurotrack sim``.

Run it as a process: ``neurotrack sim --can-interface socketcan
--can-channel vcan0 --fault silent-left@5``. The node ids, direction signs and
gear ratio must match the daemon's configuration.
"""

from sim.odrive.axis import (
    AXIS_STATE_CLOSED_LOOP_CONTROL,
    AXIS_STATE_IDLE,
    CONTROL_MODE_VELOCITY,
    ERROR_DRV_FAULT,
    ERROR_WATCHDOG_TIMER_EXPIRED,
    EmulatedAxis,
)
from sim.odrive.cli import add_arguments, options_from_args, serve
from sim.odrive.faults import FAULT_KINDS, FaultInjector, FaultSpec, parse_fault
from sim.odrive.rover import DEFAULT_DBC_PATH, OdriveSimOptions, SimulatedOdriveRover

__all__ = [
    "AXIS_STATE_CLOSED_LOOP_CONTROL",
    "AXIS_STATE_IDLE",
    "CONTROL_MODE_VELOCITY",
    "DEFAULT_DBC_PATH",
    "ERROR_DRV_FAULT",
    "ERROR_WATCHDOG_TIMER_EXPIRED",
    "FAULT_KINDS",
    "EmulatedAxis",
    "FaultInjector",
    "FaultSpec",
    "OdriveSimOptions",
    "SimulatedOdriveRover",
    "add_arguments",
    "options_from_args",
    "parse_fault",
    "serve",
]
