"""A rover that cannot turn on the spot (a car's steering): its commands and its planned corners."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.config import RoverConfig
from service.tracking.batch import BatchLimits
from service.tracking.batch import apply_limits as batch_apply_limits
from service.tracking.limits import RoverLimits, apply_limits
from service.tracking.paths import PlannedWaypointPath
from service.tracking.speed_profile import CornerPiece, ProfileLimits
from service.tracking.types import Twist2D

CAR = RoverLimits(max_speed_mps=1.5, max_turn_rate_radps=1.5, max_wheel_speed_radps=20.0, max_accel_mps2=1.0,
                  max_ang_accel_radps2=2.0, min_turn_radius_m=0.9)


def test_a_command_tighter_than_the_turning_radius_keeps_its_speed_and_turns_at_the_radius() -> None:
    limited = apply_limits(0.5, 1.5, Twist2D(0.5, 0.55), 0.01, CAR)
    assert limited.twist.v_mps == 0.5 and limited.twist.w_radps == pytest.approx(0.5 / 0.9)
    assert limited.limited_by == ("min_turn_radius",)
    assert apply_limits(0.0, 0.5, Twist2D(0.0, 0.0), 0.01, CAR).twist.w_radps == 0.0  # no turn at rest
    assert apply_limits(-0.5, -1.0, Twist2D(-0.5, -0.55), 0.01, CAR).twist.w_radps == pytest.approx(-0.5 / 0.9)
    # Within the radius, and exactly at it: untouched; and a rover without one (the default) turns on the spot.
    assert apply_limits(0.9, 0.5, Twist2D(0.9, 0.5), 0.01, CAR).limited_by == ()
    assert apply_limits(0.9, 1.0, Twist2D(0.9, 1.0), 0.01, CAR).limited_by == ()
    assert apply_limits(0.0, 0.5, Twist2D(0.0, 0.5), 0.01, RoverLimits()).twist.w_radps == 0.5


def test_the_batch_limits_cut_the_turn_rate_as_the_scalar_ones() -> None:
    rng = np.random.default_rng(3)
    v, w = rng.uniform(-1.5, 1.5, 400), rng.uniform(-2.0, 2.0, 400)
    v_prev, w_prev = v + rng.uniform(-0.01, 0.01, 400), w + rng.uniform(-0.02, 0.02, 400)
    ones = np.ones(400)
    batch = BatchLimits(CAR.max_speed_mps * ones, CAR.max_turn_rate_radps * ones, CAR.max_wheel_speed_radps * ones,
                        CAR.max_accel_mps2 * ones, CAR.max_ang_accel_radps2 * ones, CAR.wheel_radius_m,
                        CAR.track_width_m, CAR.min_turn_radius_m)
    bv, bw = batch_apply_limits(v, w, v_prev, w_prev, 0.01, batch)
    for i in range(400):
        scalar = apply_limits(float(v[i]), float(w[i]), Twist2D(float(v_prev[i]), float(w_prev[i])), 0.01, CAR).twist
        assert (bv[i], bw[i]) == pytest.approx((scalar.v_mps, scalar.w_radps), abs=1e-12)


def test_the_planned_corners_are_no_tighter_than_the_radius_allows() -> None:
    limits = ProfileLimits.from_rover(CAR, 1.0, actuator_lag_s=0.2, corner_tolerance_m=0.1)
    assert limits.max_curvature_radpm == pytest.approx(0.8 / 0.9)
    path = PlannedWaypointPath([(0.0, 0.0), (15.0, 0.0), (15.0, 10.0)], 1.0, 0.5, limits)
    corner = next(p for p in path.pieces if isinstance(p, CornerPiece))
    assert max(abs(k) for k in corner.kappas) <= limits.max_curvature_radpm * (1 + 1e-12)
    # The tightest curve a car can drive passes farther from the vertex than the tolerance asks.
    middle = corner.pose_at(0.5 * corner.length_m)
    assert math.hypot(15.0 - middle[0], 0.0 - middle[1]) > limits.corner_tolerance_m
    # Without a radius the same corner keeps to the tolerance.
    free = PlannedWaypointPath([(0.0, 0.0), (15.0, 0.0), (15.0, 10.0)], 1.0, 0.5,
                               ProfileLimits.from_rover(_without_radius(), 1.0, 0.2, 0.1))
    tight = next(p for p in free.pieces if isinstance(p, CornerPiece))
    tight_middle = tight.pose_at(0.5 * tight.length_m)
    assert math.hypot(15.0 - tight_middle[0], tight_middle[1]) <= 0.1 + 1e-6


def _without_radius() -> RoverLimits:
    return RoverLimits(max_speed_mps=1.5, max_turn_rate_radps=1.5, max_wheel_speed_radps=20.0, max_accel_mps2=1.0,
                       max_ang_accel_radps2=2.0)


def test_a_negative_or_endless_radius_is_refused_naming_it() -> None:
    for radius in (-0.5, math.inf, math.nan):
        with pytest.raises(ValueError, match=r"RoverLimits\.min_turn_radius_m must be >= 0 and finite"):
            RoverLimits(min_turn_radius_m=radius)


def test_the_config_gives_the_radius_to_the_limits_and_refuses_a_negative_one() -> None:
    assert RoverConfig.model_validate({"min_turn_radius_m": 0.9}).rover_limits().min_turn_radius_m == 0.9
    assert RoverConfig().rover_limits().min_turn_radius_m == 0.0
    with pytest.raises(ValueError, match="min_turn_radius_m"):
        RoverConfig.model_validate({"min_turn_radius_m": -1.0})
