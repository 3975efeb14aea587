"""The rover's limits at exact hand-worked values: which limit acts (and which does not,
exactly at its edge), the factor each one applies, the acceleration step, the refusals;
and the arc integration where its small-angle series takes over."""

from __future__ import annotations

import itertools
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.tracking.kinematics import integrate_arc, odometry_update, wheel_speeds_from_twist
from service.tracking.limits import RoverLimits, apply_limits, limit_acceleration, ramp_down, saturate_speed
from service.tracking.types import Pose2D, Twist2D

REST = Twist2D(0.0, 0.0)
FIELDS = ("max_speed_mps", "max_turn_rate_radps", "max_wheel_speed_radps", "max_accel_mps2",
          "max_ang_accel_radps2", "wheel_radius_m", "track_width_m")


def test_default_limits_limit_nothing_and_describe_a_small_rover() -> None:
    limits = RoverLimits()
    assert (limits.wheel_radius_m, limits.track_width_m) == (0.1, 0.5)
    assert all(getattr(limits, name) == math.inf for name in FIELDS[:5])
    out = apply_limits(40.0, -25.0, REST, 0.001, limits)
    assert (out.twist.v_mps, out.twist.w_radps, out.limited_by) == (40.0, -25.0, ())


@pytest.mark.parametrize("field", FIELDS)
@pytest.mark.parametrize("value", [0.0, -0.5, math.nan])
def test_every_limit_field_refuses_zero_negative_and_nan(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=f"RoverLimits.{field} must be > 0"):
        RoverLimits(**{field: value})


@pytest.mark.parametrize("field", FIELDS)
def test_every_limit_field_accepts_a_small_positive_value(field: str) -> None:
    assert getattr(RoverLimits(**{field: 1e-3}), field) == 1e-3


# --- which limit acts ------------------------------------------------------------------------

SPEED = RoverLimits(max_speed_mps=1.25)
TURN = RoverLimits(max_turn_rate_radps=0.5)
# fastest wheel = (|v| + 0.25 |w|) / 0.1
WHEEL = RoverLimits(max_wheel_speed_radps=15.0, wheel_radius_m=0.1, track_width_m=0.5)


@pytest.mark.parametrize(("v", "w", "limits", "expected", "acted"), [
    (1.25, 0.0, SPEED, (1.25, 0.0), ()),  # exactly at the limit: not acting
    (-1.25, 3.0, SPEED, (-1.25, 3.0), ()),
    (2.5, 1.0, SPEED, (1.25, 0.5), ("max_speed",)),
    (-2.5, -1.0, SPEED, (-1.25, -0.5), ("max_speed",)),
    (1.0, 0.5, TURN, (1.0, 0.5), ()),
    (1.0, -0.5, TURN, (1.0, -0.5), ()),
    (1.0, 2.0, TURN, (0.25, 0.5), ("max_turn_rate",)),
    (-1.0, -2.0, TURN, (-0.25, -0.5), ("max_turn_rate",)),
    (1.0, 2.0, WHEEL, (1.0, 2.0), ()),  # (1 + 0.5) / 0.1 = 15: at the limit
    (-1.0, -2.0, WHEEL, (-1.0, -2.0), ()),
    (2.5, 2.0, WHEEL, (1.5 * 2.5 / 3.0, 1.5 * 2.0 / 3.0), ("max_wheel_speed",)),  # (2.5 + 0.5) / 0.1 = 30
    (-2.5, 2.0, WHEEL, (-1.25, 1.0), ("max_wheel_speed",)),
    (0.0, -12.0, WHEEL, (0.0, -6.0), ("max_wheel_speed",)),  # turning on the spot: 0.25 * 12 / 0.1 = 30
])
def test_each_speed_limit_acts_by_one_factor_and_names_itself(v: float, w: float, limits: RoverLimits,
                                                              expected: tuple[float, float],
                                                              acted: tuple[str, ...]) -> None:
    v_out, w_out, names = saturate_speed(v, w, limits)
    assert (v_out, w_out) == pytest.approx(expected, abs=1e-12)
    assert names == acted
    out = apply_limits(v, w, REST, 1.0, limits)
    assert (out.twist.v_mps, out.twist.w_radps) == pytest.approx(expected, abs=1e-12)
    assert out.limited_by == acted


def test_the_smallest_factor_wins_whichever_limit_gives_it() -> None:
    limits = RoverLimits(max_speed_mps=1.0, max_turn_rate_radps=0.8, max_wheel_speed_radps=100.0)
    # Speed factor 0.5, turn factor 0.8: speed wins.
    assert saturate_speed(2.0, 1.0, limits)[:2] == pytest.approx((1.0, 0.5))
    # Speed factor 0.8, turn factor 0.4: turn wins.
    assert saturate_speed(1.25, 2.0, limits)[:2] == pytest.approx((0.5, 0.8))
    # All three act; the wheel limit is the tightest: (2 + 0.25 * 4) / 0.1 = 30 -> factor 0.1.
    tight = RoverLimits(max_speed_mps=1.0, max_turn_rate_radps=2.0, max_wheel_speed_radps=3.0)
    v_out, w_out, names = saturate_speed(2.0, 4.0, tight)
    assert (v_out, w_out) == pytest.approx((0.2, 0.4))
    assert names == ("max_speed", "max_turn_rate", "max_wheel_speed")
    # All three act; the speed limit is the tightest.
    loose_wheel = RoverLimits(max_speed_mps=0.5, max_turn_rate_radps=3.0, max_wheel_speed_radps=25.0)
    v_out, w_out, names = saturate_speed(2.0, 4.0, loose_wheel)
    assert (v_out, w_out) == pytest.approx((0.5, 1.0))
    assert names == ("max_speed", "max_turn_rate", "max_wheel_speed")


# --- the acceleration limit ------------------------------------------------------------------

ACCEL = RoverLimits(max_accel_mps2=2.0, max_ang_accel_radps2=6.0)


@pytest.mark.parametrize(("target", "previous", "dt", "expected", "acted"), [
    # dv 0.25 = 2 * 0.125, dw 0.75 = 6 * 0.125: both exactly at their limits, not acting.
    (Twist2D(0.25, 0.75), REST, 0.125, Twist2D(0.25, 0.75), False),
    (Twist2D(-0.25, -0.75), REST, 0.125, Twist2D(-0.25, -0.75), False),
    # Linear binds: allowed 0.2 of dv 1.0, angular would allow 0.6 / 2 = 0.3.
    (Twist2D(1.0, 2.0), REST, 0.1, Twist2D(0.2, 0.4), True),
    (Twist2D(-1.0, 2.0), REST, 0.1, Twist2D(-0.2, 0.4), True),
    # Angular binds: allowed 0.6 of dw 3.0 -> 0.2, linear would allow 0.2 / 0.5 = 0.4.
    (Twist2D(0.5, -3.0), REST, 0.1, Twist2D(0.1, -0.6), True),
    # From a moving command toward a slower one.
    (Twist2D(0.0, 0.0), Twist2D(1.0, 1.5), 0.1, Twist2D(0.8, 1.2), True),
    (Twist2D(1.5, 1.0), Twist2D(1.0, 1.0), 0.1, Twist2D(1.2, 1.0), True),
])
def test_acceleration_limit_moves_along_the_straight_line_as_far_as_both_allow(
        target: Twist2D, previous: Twist2D, dt: float, expected: Twist2D, acted: bool) -> None:
    out, did = limit_acceleration(target, previous, dt, ACCEL)
    assert (out.v_mps, out.w_radps) == pytest.approx((expected.v_mps, expected.w_radps), abs=1e-12)
    assert did is acted
    limited = apply_limits(target.v_mps, target.w_radps, previous, dt, ACCEL)
    assert limited.limited_by == (("max_accel",) if acted else ())
    assert (limited.twist.v_mps, limited.twist.w_radps) == pytest.approx((out.v_mps, out.w_radps), abs=1e-12)


def test_no_time_means_no_change_and_the_acceleration_limit_says_it_acted() -> None:
    out = apply_limits(1.0, 0.5, Twist2D(0.3, -0.1), 0.0, ACCEL)
    assert (out.twist.v_mps, out.twist.w_radps) == (0.3, -0.1)
    assert out.limited_by == ("max_accel",)
    same = apply_limits(0.3, -0.1, Twist2D(0.3, -0.1), 0.0, ACCEL)
    assert same.limited_by == ()


def test_saturation_then_acceleration_are_both_named_in_order() -> None:
    limits = RoverLimits(max_speed_mps=1.0, max_accel_mps2=1.0)
    out = apply_limits(4.0, 2.0, REST, 0.1, limits)  # saturated to (1, 0.5), then 0.1 of the way
    assert out.limited_by == ("max_speed", "max_accel")
    assert (out.twist.v_mps, out.twist.w_radps) == pytest.approx((0.1, 0.05))


def test_apply_limits_refuses_a_negative_dt() -> None:
    with pytest.raises(ValueError, match="dt_s must be >= 0"):
        apply_limits(0.0, 0.0, REST, -0.001, ACCEL)


def test_ramp_down_takes_the_hand_counted_number_of_steps() -> None:
    # 1 m/s at 2 m/s^2 and 1.5 rad/s at 6 rad/s^2: the linear limit binds, 0.5 s = 50 steps of 10 ms,
    # each taking 0.02 m/s off and keeping the ratio w / v = 1.5.
    commands = [Twist2D(1.0, 1.5)]
    while commands[-1] != REST and len(commands) < 1000:  # bounded: a ramp that never ends fails below
        commands.append(ramp_down(commands[-1], 0.01, ACCEL))
    assert len(commands) - 1 == 50
    for before, after in itertools.pairwise(commands[:-1]):
        assert before.v_mps - after.v_mps == pytest.approx(0.02, abs=1e-12)
        assert after.w_radps == pytest.approx(1.5 * after.v_mps, abs=1e-12)
    assert ramp_down(REST, 0.01, ACCEL) == REST


# --- the arc integration ---------------------------------------------------------------------


def test_small_heading_change_uses_an_accurate_series() -> None:
    # |w dt / 2| just under 1e-6, over a long distance so an error in the series shows.
    v, w, dt = 1e6, 1.8e-6, 1.0
    half = 0.5 * w * dt
    pose = integrate_arc(Pose2D(0.0, 0.0, 0.0), v, w, dt)
    distance = v * dt * math.sin(half) / half
    assert pose.x_m == pytest.approx(distance * math.cos(half), rel=2e-15)
    assert pose.y_m == pytest.approx(distance * math.sin(half), rel=1e-12)
    assert pose.theta_rad == pytest.approx(w * dt, rel=1e-15)


@settings(max_examples=200, deadline=None)
@given(x=st.floats(-50, 50), y=st.floats(-50, 50), theta=st.floats(-math.pi, math.pi), v=st.floats(-3, 3),
       w=st.one_of(st.floats(0.01, 3.0), st.floats(-3.0, -0.01)), dt=st.floats(0.001, 2.0))
def test_arc_integration_matches_the_closed_form_circle(x: float, y: float, theta: float, v: float,
                                                         w: float, dt: float) -> None:
    pose = integrate_arc(Pose2D(x, y, theta), v, w, dt)
    radius = v / w
    assert pose.x_m == pytest.approx(x + radius * (math.sin(theta + w * dt) - math.sin(theta)), abs=1e-9)
    assert pose.y_m == pytest.approx(y - radius * (math.cos(theta + w * dt) - math.cos(theta)), abs=1e-9)
    assert math.cos(pose.theta_rad - theta - w * dt) == pytest.approx(1.0, abs=1e-12)


def test_odometry_of_a_turn_on_the_spot_and_of_a_straight_run() -> None:
    R, D_w = 0.1, 0.5
    # Left forward, right back, by 2.5 rad each: heading changes by 0.1 * 5 / 0.5 = 1 rad, no move.
    pose = odometry_update(Pose2D(1.0, 2.0, 0.5), 2.5, -2.5, R, D_w)
    assert (pose.x_m, pose.y_m, pose.theta_rad) == pytest.approx((1.0, 2.0, 1.5))
    pose = odometry_update(Pose2D(1.0, 2.0, 0.5), 10.0, 10.0, R, D_w)
    assert (pose.x_m, pose.y_m, pose.theta_rad) == pytest.approx((1.0 + math.cos(0.5), 2.0 + math.sin(0.5), 0.5))
    wheels = wheel_speeds_from_twist(-0.5, -2.0, R, D_w)
    assert (wheels.left_radps, wheels.right_radps) == pytest.approx((-10.0, 0.0))
