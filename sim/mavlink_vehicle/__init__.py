"""A simulated ArduPilot-Rover-like vehicle on MAVLink, with the diff-drive plant behind it.

It behaves as ArduPilot Rover does where the daemon can tell (the numbers and
rules come from Rover's and GCS_MAVLink's sources):

- HEARTBEAT at 1 Hz with Rover's custom mode and MAV_MODE_FLAG_SAFETY_ARMED;
  modes by MAV_CMD_DO_SET_MODE (param1 with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
  param2 the custom mode: 0 MANUAL, 4 HOLD, 10 AUTO, 15 GUIDED; GUIDED and AUTO
  need a position estimate); arming by MAV_CMD_COMPONENT_ARM_DISARM, refused
  until the start-up delay has passed (the EKF "converging"); every command is
  answered with a COMMAND_ACK addressed to the sender.
- Streams (HEARTBEAT, SYS_STATUS, ATTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT,
  EKF_STATUS_REPORT) at 1 Hz by default; MAV_CMD_SET_MESSAGE_INTERVAL changes
  one, and an interval shorter than 1/(0.8 x SCHED_LOOP_RATE) (whole ms, as
  ArduPilot counts) is refused with MAV_RESULT_DENIED and a STATUSTEXT.
  LOCAL_POSITION_NED and GLOBAL_POSITION_INT are not sent before the EKF has a
  position; messages go out from the main loop, which runs at SCHED_LOOP_RATE.
- SYS_STATUS carries MAV_SYS_STATUS_PREARM_CHECK (healthy once ready, or armed);
  EKF_STATUS_REPORT's flags show attitude only until ready, then a full solution.
- SET_POSITION_TARGET_LOCAL_NED as Rover reads it: ignored unless GUIDED with an
  EKF origin, frames LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED, BODY_OFFSET_NED; the
  position, velocity and acceleration groups count as ignored when *any* of their
  x/y ignore bits is set; a target whose acceleration is not ignored is refused
  with "Ignoring SET_POSITION_TARGET_LOCAL_NED; set ACC_IGNORE in mask". The
  velocity + yaw-rate form drives at ``sign(vx) * |(vx, vy)|`` capped by WP_SPEED,
  turning at the yaw rate (capped like ATC_STR_RAT_MAX); the yaw-rate-only form
  turns on the spot. Position and heading targets are not simulated (ignored).
  Without a new target for GUID_TIMEOUT (3 s) the rover stops and says
  "target not received last 3.0 secs, stopping". Disarmed, it does not move.
- Missions both ways (item 0 is home, as in ArduPilot): download by
  MISSION_REQUEST_LIST / MISSION_REQUEST_INT (or MISSION_REQUEST), upload by
  MISSION_COUNT answered with MISSION_REQUEST, re-requested after 1 s, cancelled
  after 8 s of silence; GPS_GLOBAL_ORIGIN and HOME_POSITION on
  MAV_CMD_REQUEST_MESSAGE, SET_GPS_GLOBAL_ORIGIN and MAV_CMD_DO_SET_HOME.
- Faults to inject: link loss (silent and deaf), reboot (time_boot_ms restarts,
  mode, arming, streams and EKF reset; the new EKF origin is where the rover is),
  a pilot switching to HOLD or MANUAL or disarming, the pose streams stopping,
  and dropping the next N incoming messages of a type.

Endpoints: ``udpin:HOST:PORT`` (listen, answer the last sender),
``udpout:HOST:PORT``, ``tcpin:HOST:PORT`` (a server, like SITL's 5760; ``tcp:``
means the same here). Run it on its own with ``neurotrack sim --mavlink ENDPOINT``.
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
