"""A corner's curve on short legs: the turn rate it asks for rises no faster than the angular acceleration."""

from __future__ import annotations

import math

from service.tracking.limits import RoverLimits
from service.tracking.paths import PlannedWaypointPath
from service.tracking.speed_profile import (
    CornerPiece,
    ProfileLimits,
    corner_speed_mps,
    piece_speed_cap_mps,
    ramp_speed_limit_mps,
)

ROVER = RoverLimits(max_speed_mps=1.2, max_turn_rate_radps=2.5, max_wheel_speed_radps=15.0, max_accel_mps2=2.0,
                    max_ang_accel_radps2=6.0, wheel_radius_m=0.1, track_width_m=0.5)
LIMITS = ProfileLimits.from_rover(ROVER, 1.0, actuator_lag_s=0.05, corner_tolerance_m=0.04)


def polygon(radius_m: float, sides: int) -> list[tuple[float, float]]:
    """A circle as a polyline: small turns on short legs (as a path sampled from a curve is)."""
    return [(radius_m * math.sin(2 * math.pi * i / sides), radius_m * (1 - math.cos(2 * math.pi * i / sides)))
            for i in range(sides + 1)]


def test_the_desired_turn_rate_on_a_sampled_circle_rises_within_the_planned_angular_acceleration() -> None:
    path = PlannedWaypointPath(polygon(1.0, 24), 1.0, 0.5, LIMITS)
    corners = [p for p in path.pieces if isinstance(p, CornerPiece)]
    assert len(corners) == 23
    # Small turns: their ramps are cut short, and those set the speed, not the peak curvature.
    assert all(ramp_speed_limit_mps(c, LIMITS) < corner_speed_mps(c.kappa_radpm, LIMITS) for c in corners)
    assert all(piece_speed_cap_mps(c, LIMITS) == ramp_speed_limit_mps(c, LIMITS) for c in corners)
    # The desired point run along the path with the rover on it: w_d = v_r kappa, step by step.
    dt_s, t_s, w_prev, steepest = 0.01, 0.0, 0.0, 0.0
    desired = path.sample(0.0, path.smooth_pose_at(0.0)[0])
    while not desired.finished and t_s < 60.0:
        t_s += dt_s
        desired = path.sample(t_s, desired.pose)
        steepest = max(steepest, abs(desired.w_d - w_prev) / dt_s)
        w_prev = desired.w_d
    assert desired.finished
    # Within the planned angular acceleration (the rover's own is 1.25 x that), with the speed's own changes.
    assert steepest <= 1.1 * LIMITS.max_ang_accel_radps2, steepest
