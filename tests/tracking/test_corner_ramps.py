"""A corner's curve on short legs: the turn rate it asks for rises no faster than the angular acceleration."""

from __future__ import annotations

import math

import pytest

from service.tracking.limits import RoverLimits
from service.tracking.paths import PlannedWaypointPath
from service.tracking.speed_profile import (
    CornerPiece,
    ProfileLimits,
    corner_curvature,
    corner_speed_mps,
    integrate_corner,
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


def piece_with(kappas: tuple[float, ...], ds_m: float) -> CornerPiece:
    zeros = tuple(0.0 for _ in kappas)
    return CornerPiece(0.0, ds_m * (len(kappas) - 1), zeros, zeros, zeros, kappas, ds_m, max(kappas))


def test_the_ramp_speed_is_set_by_the_steepest_change_of_curvature() -> None:
    # Steps of 1, 2, 1 and 2 per 0.1 m: the steepest is 20 /m^2, so v^2 * 20 = alpha.
    piece = piece_with((0.0, 1.0, 3.0, 2.0, 0.0), 0.1)
    assert ramp_speed_limit_mps(piece, LIMITS) == math.sqrt(LIMITS.max_ang_accel_radps2 / 20.0)
    # Gentle: 0.05 /m per 0.1 m, 0.5 /m^2.
    assert ramp_speed_limit_mps(piece_with((0.0, 0.05, 0.1), 0.1), LIMITS) == pytest.approx(
        math.sqrt(LIMITS.max_ang_accel_radps2 / 0.5))
    # No change of curvature at all: no limit from the ramps.
    assert ramp_speed_limit_mps(piece_with((0.0, 0.0, 0.0), 0.1), LIMITS) == math.inf


def test_the_curves_samples_carry_the_curvature_the_scalar_definition_gives() -> None:
    turn, kappa, transition = 1.0, 2.0, 0.3  # ramps of 0.3 m, an arc of 0.2 m
    xs, ys, thetas, kappas, ds = integrate_corner(turn, kappa, transition, 50)
    arc = turn / kappa - transition
    assert kappas == pytest.approx([corner_curvature(k * ds, kappa, transition, arc) for k in range(51)], abs=1e-12)
    assert kappas[10] == pytest.approx(kappa * 10 * ds / transition) and max(kappas) == kappa
    # No ramps: a circular arc, every sample at the peak and on the circle of radius 1 / kappa.
    xs, ys, thetas, kappas, ds = integrate_corner(math.pi / 2, 2.0, 0.0, 40)
    assert all(k == 2.0 for k in kappas[1:-1])
    assert math.dist((xs[-1], ys[-1]), (0.5, 0.5)) < 1e-3 and thetas[-1] == pytest.approx(math.pi / 2)
