"""A simulated ArduPilot-Rover-like vehicle on MAVLink, with the diff-drive plant behind it.

What it simulates, and how closely it follows ArduPilot Rover, is described in
:mod:`sim.mavlink_vehicle.vehicle`.
"""

from __future__ import annotations

from sim.mavlink_vehicle.cli import add_arguments, options_from_args, serve
from sim.mavlink_vehicle.options import (
    FAULT_KINDS,
    MODE_AUTO,
    MODE_GUIDED,
    MODE_HOLD,
    MODE_MANUAL,
    FaultSpec,
    MissionWaypoint,
    VehicleSimOptions,
    load_mission_file,
    offset_location_e7,
)
from sim.mavlink_vehicle.vehicle import SimulatedRover

__all__ = [
    "FAULT_KINDS",
    "MODE_AUTO",
    "MODE_GUIDED",
    "MODE_HOLD",
    "MODE_MANUAL",
    "FaultSpec",
    "MissionWaypoint",
    "SimulatedRover",
    "VehicleSimOptions",
    "add_arguments",
    "load_mission_file",
    "offset_location_e7",
    "options_from_args",
    "serve",
]
