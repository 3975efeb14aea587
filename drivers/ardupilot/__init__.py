"""ArduPilot Rover over MAVLink: its pose, guided velocity control, and its mission, one module per role.

- :class:`AutopilotPose` (a :class:`PoseSource`) asks for LOCAL_POSITION_NED and
  ATTITUDE at a rate with MAV_CMD_SET_MESSAGE_INTERVAL, reads the acks (a rate
  above 0.8 x the autopilot's SCHED_LOOP_RATE is refused, so it steps down and
  reports the rate granted), pairs the two messages on ``time_boot_ms``, maps the
  autopilot's clock onto ours, and reports an autopilot reboot as a fault.
- :class:`GuidedVelocity` (an :class:`Actuator`) waits for the autopilot to be
  ready (heartbeat, EKF, pre-arm checks, an origin), sets GUIDED and arms when
  configured to (else waits for a pilot to), streams SET_POSITION_TARGET_LOCAL_NED
  in MAV_FRAME_BODY_NED with forward speed and yaw rate, and reports a pilot
  taking over or the heartbeat stopping.
- :func:`download_mission` fetches the mission; :func:`mission_to_local_polyline`
  reads the vehicle's origin and turns the waypoints into north/east metres
  about it (:func:`waypoints_to_local` is the conversion alone).

Our local frame is MAVLink's local NED exactly, so x, y and yaw go straight in.

The velocity type mask: ArduPilot Rover treats the velocity as ignored as soon as
*either* the VX or the VY ignore bit is set (its mask for "velocity ignored" is
VX|VY and it tests any bit), and likewise for position (X|Y) and acceleration
(AX|AY). So the target sends ``vy = 0`` with VX and VY *used*, ignores position,
VZ, acceleration and yaw, and uses the yaw rate. Setting VY_IGNORE would make
Rover turn on the spot at zero speed.
"""

from drivers.ardupilot.geo import LOCATION_SCALING_FACTOR_M, GeoOrigin, global_to_local_ne
from drivers.ardupilot.guided import GuidedVelocity
from drivers.ardupilot.mission import (
    MissionItem,
    download_mission,
    mission_to_local_polyline,
    read_origin,
    waypoints_to_local,
)
from drivers.ardupilot.monitor import AutopilotMonitor
from drivers.ardupilot.pose import AutopilotPose
from drivers.ardupilot.rover import (
    EKF_BAD_FLAGS,
    EKF_REQUIRED_FLAGS,
    MODE_AUTO,
    MODE_GUIDED,
    MODE_HOLD,
    MODE_MANUAL,
    ROVER_MODE_NAMES,
    TYPE_MASK_SPEED_AND_YAW_RATE,
    ekf_ready,
    mode_name,
)

__all__ = [
    "EKF_BAD_FLAGS",
    "EKF_REQUIRED_FLAGS",
    "LOCATION_SCALING_FACTOR_M",
    "MODE_AUTO",
    "MODE_GUIDED",
    "MODE_HOLD",
    "MODE_MANUAL",
    "ROVER_MODE_NAMES",
    "TYPE_MASK_SPEED_AND_YAW_RATE",
    "AutopilotMonitor",
    "AutopilotPose",
    "GeoOrigin",
    "GuidedVelocity",
    "MissionItem",
    "download_mission",
    "ekf_ready",
    "global_to_local_ne",
    "mission_to_local_polyline",
    "mode_name",
    "read_origin",
    "waypoints_to_local",
]
