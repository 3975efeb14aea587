"""Differential-drive kinematics: the unicycle (2) and the wheel speeds (25)-(26).

Pure functions, shared by the controller (commands to wheels), the wheel
odometry (wheels to pose) and the simulated plant.
"""

from __future__ import annotations

import math

from service.tracking.types import Pose2D, Twist2D, WheelSpeeds, require_finite, wrap_angle_rad

#: Below this heading change over one step, the arc is integrated as a straight
#: segment (the series of sin(x)/x), where dividing by w would lose precision.
_SMALL_DTHETA_RAD = 1e-6


def wheel_speeds_from_twist(v_mps: float, w_radps: float, R_m: float, D_w_m: float) -> WheelSpeeds:
    """Equations (25)-(26) in the project's NED frame.

    The paper's frame turns counter-clockwise for positive ``w`` and writes
    ``ω_L = (v - D_w w/2)/R``, ``ω_R = (v + D_w w/2)/R``. In local NED a
    positive ``w`` (yaw rate, clockwise seen from above) turns the rover to
    its right, so the wheels swap roles: ``ω_L = (v + D_w w/2)/R``,
    ``ω_R = (v - D_w w/2)/R``. Positive wheel speeds drive the rover forward.
    """
    half_track_w = 0.5 * D_w_m * w_radps
    return WheelSpeeds((v_mps + half_track_w) / R_m, (v_mps - half_track_w) / R_m)  # (left, right; positional: cheaper)


def twist_from_wheel_speeds(wheels: WheelSpeeds, R_m: float, D_w_m: float) -> Twist2D:
    """The inverse of (25)-(26), in the NED sense of ``w`` (clockwise positive)."""
    v_mps = 0.5 * R_m * (wheels.left_radps + wheels.right_radps)
    w_radps = R_m * (wheels.left_radps - wheels.right_radps) / D_w_m
    return Twist2D(v_mps, w_radps)


def integrate_arc(pose: Pose2D, v_mps: float, w_radps: float, dt_s: float) -> Pose2D:
    """Move the unicycle (2) exactly for ``dt_s`` at constant ``v`` and ``w``.

    The robot follows a circular arc; with heading change ``Δθ = w dt`` the
    displacement is ``v dt · sinc(Δθ/2)`` along the mean heading ``θ + Δθ/2``.
    """
    require_finite("integrate_arc", "x_m y_m theta_rad v_mps w_radps dt_s",
                   pose.x_m, pose.y_m, pose.theta_rad, v_mps, w_radps, dt_s)
    dtheta_rad = w_radps * dt_s
    half = 0.5 * dtheta_rad
    chord_factor = 1.0 - half * half / 6.0 if abs(half) < _SMALL_DTHETA_RAD else math.sin(half) / half
    distance_m = v_mps * dt_s * chord_factor
    mean_heading_rad = pose.theta_rad + half
    return Pose2D(pose.x_m + distance_m * math.cos(mean_heading_rad),  # (x, y, theta; positional: cheaper)
                  pose.y_m + distance_m * math.sin(mean_heading_rad),
                  wrap_angle_rad(pose.theta_rad + dtheta_rad))


def odometry_update(pose: Pose2D, d_left_rad: float, d_right_rad: float, R_m: float, D_w_m: float) -> Pose2D:
    """Dead-reckon one encoder update: wheel turns → distance and heading change by
    the inverse of (25)-(26) → the pose moved along the exact arc."""
    distance_m = 0.5 * R_m * (d_left_rad + d_right_rad)
    dtheta_rad = R_m * (d_left_rad - d_right_rad) / D_w_m
    return integrate_arc(pose, distance_m, dtheta_rad, 1.0)
