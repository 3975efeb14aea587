"""ArduPilot Rover facts: custom modes, the guided velocity type mask, EKF flags.

The velocity type mask: ArduPilot Rover treats the velocity as ignored as soon as
*either* the VX or the VY ignore bit is set (its mask for "velocity ignored" is
VX|VY and it tests any bit), and likewise for position (X|Y) and acceleration
(AX|AY). So the target sends ``vy = 0`` with VX and VY *used*, ignores position,
VZ, acceleration and yaw, and uses the yaw rate. Setting VY_IGNORE would make
Rover turn on the spot at zero speed.
"""

from __future__ import annotations

import logging

from pymavlink.dialects.v20 import ardupilotmega as mavlink

#: Rover's custom modes (HEARTBEAT.custom_mode, DO_SET_MODE param2).
MODE_MANUAL = 0
MODE_HOLD = 4
MODE_AUTO = 10
MODE_GUIDED = 15
#: The mode Rover reports while it starts up (its heartbeat then says MAV_STATE_CALIBRATING).
MODE_INITIALISING = 16
ROVER_MODE_NAMES: dict[int, str] = {
    0: "MANUAL", 1: "ACRO", 3: "STEERING", 4: "HOLD", 5: "LOITER", 6: "FOLLOW", 7: "SIMPLE",
    8: "DOCK", 9: "CIRCLE", 10: "AUTO", 11: "RTL", 12: "SMART_RTL", 15: "GUIDED", 16: "INITIALISING",
}

#: SET_POSITION_TARGET_LOCAL_NED type mask for forward speed (vx, with vy = 0) and yaw rate:
#: position, vz, acceleration and yaw ignored; vx, vy and yaw_rate used (see the module doc).
TYPE_MASK_SPEED_AND_YAW_RATE = (
    mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
)

#: EKF_STATUS_REPORT flags that must all be set for a usable local position...
EKF_REQUIRED_FLAGS = mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_HORIZ | mavlink.EKF_POS_HORIZ_REL
#: ...and flags that must all be clear.
EKF_BAD_FLAGS = mavlink.EKF_CONST_POS_MODE | mavlink.EKF_UNINITIALIZED | mavlink.EKF_GPS_GLITCHING


#: HEARTBEAT.system_status values an autopilot reports only while it boots.
BOOT_STATES = {mavlink.MAV_STATE_UNINIT: "UNINIT", mavlink.MAV_STATE_BOOT: "BOOT"}


def boot_heartbeat(custom_mode: int, system_status: int) -> str | None:
    """What in a heartbeat says the autopilot is booting (``"status BOOT"``, ``"mode INITIALISING"``),
    or None. Measured on ArduPilot Rover SITL: from launch it sends mode INITIALISING with
    MAV_STATE_CALIBRATING for about 1.3 s, then MANUAL, disarmed, MAV_STATE_ACTIVE."""
    if system_status in BOOT_STATES:
        return f"status {BOOT_STATES[system_status]}"
    if custom_mode == MODE_INITIALISING:
        return "mode INITIALISING"
    return None


def mode_name(custom_mode: int | None) -> str:
    if custom_mode is None:
        return "unknown"
    return ROVER_MODE_NAMES.get(custom_mode, f"mode {custom_mode}")


def ekf_ready(flags: int) -> bool:
    """True when an EKF_STATUS_REPORT's flags give a usable local position."""
    return (flags & EKF_REQUIRED_FLAGS) == EKF_REQUIRED_FLAGS and not flags & EKF_BAD_FLAGS


def severity_level(severity: int) -> int:
    if severity <= mavlink.MAV_SEVERITY_ERROR:
        return logging.ERROR
    if severity == mavlink.MAV_SEVERITY_WARNING:
        return logging.WARNING
    if severity <= mavlink.MAV_SEVERITY_INFO:
        return logging.INFO
    return logging.DEBUG

