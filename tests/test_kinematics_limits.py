"""Wheel kinematics (25)-(26) and the rover's limits."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.tracking.kinematics import integrate_arc, odometry_update, twist_from_wheel_speeds, wheel_speeds_from_twist
from service.tracking.limits import RoverLimits, apply_limits, ramp_down, saturate_speed
from service.tracking.types import NonFiniteInputError, Pose2D, Twist2D

R, D_W = 0.1, 0.5


def test_wheel_speeds_hand_case() -> None:
    # v = 1, w = 0.4 (NED: turning right): the left wheel runs faster.
    wheels = wheel_speeds_from_twist(1.0, 0.4, R, D_W)
    assert wheels.left_radps == pytest.approx(11.0)
    assert wheels.right_radps == pytest.approx(9.0)


@given(v=st.floats(-5, 5), w=st.floats(-5, 5))
def test_wheel_kinematics_round_trip(v: float, w: float) -> None:
    twist = twist_from_wheel_speeds(wheel_speeds_from_twist(v, w, R, D_W), R, D_W)
    assert twist.v_mps == pytest.approx(v, abs=1e-12)
    assert twist.w_radps == pytest.approx(w, abs=1e-12)


def test_arc_integration_follows_the_circle() -> None:
    # v = 1, w = 1 for pi/2 s from the origin heading 0: a quarter circle of radius 1.
    pose = integrate_arc(Pose2D(0.0, 0.0, 0.0), 1.0, 1.0, math.pi / 2)
    assert (pose.x_m, pose.y_m, pose.theta_rad) == pytest.approx((1.0, 1.0, math.pi / 2))
    # Straight: no heading change. (pytest.approx does not look inside a dataclass: compare tuples.)
    straight = integrate_arc(Pose2D(1.0, 2.0, 0.5), 2.0, 0.0, 0.5)
    assert (straight.x_m, straight.y_m, straight.theta_rad) == pytest.approx(
        (1.0 + math.cos(0.5), 2.0 + math.sin(0.5), 0.5))


def test_odometry_inverts_the_wheel_speeds() -> None:
    wheels = wheel_speeds_from_twist(0.8, -0.3, R, D_W)
    pose = odometry_update(Pose2D(0.0, 0.0, 0.0), wheels.left_radps * 2.0, wheels.right_radps * 2.0, R, D_W)
    expected = integrate_arc(Pose2D(0.0, 0.0, 0.0), 0.8, -0.3, 2.0)
    assert (pose.x_m, pose.y_m, pose.theta_rad) == pytest.approx((expected.x_m, expected.y_m, expected.theta_rad))


LIMITS = RoverLimits(max_speed_mps=1.2, max_turn_rate_radps=2.0, max_wheel_speed_radps=15.0,
                     max_accel_mps2=2.0, max_ang_accel_radps2=6.0, wheel_radius_m=R, track_width_m=D_W)


@settings(max_examples=300)
@given(v=st.floats(-20, 20), w=st.floats(-20, 20))
def test_saturation_keeps_curvature_and_meets_every_limit(v: float, w: float) -> None:
    v_out, w_out, _ = saturate_speed(v, w, LIMITS)
    assert v_out * w == pytest.approx(w_out * v, abs=1e-9)  # same curvature w / v
    assert v_out * v >= 0.0 and w_out * w >= 0.0  # same direction
    assert abs(v_out) <= LIMITS.max_speed_mps + 1e-9
    assert abs(w_out) <= LIMITS.max_turn_rate_radps + 1e-9
    wheels = wheel_speeds_from_twist(v_out, w_out, R, D_W)
    assert max(abs(wheels.left_radps), abs(wheels.right_radps)) <= LIMITS.max_wheel_speed_radps + 1e-9


def test_wheel_limit_names_itself() -> None:
    v_out, w_out, acted = saturate_speed(1.0, 2.0, LIMITS)  # fastest wheel (1 + 0.5) / 0.1 = 15: at the limit
    assert acted == ()
    v_out, w_out, acted = saturate_speed(1.1, 2.0, LIMITS)
    assert acted == ("max_wheel_speed",)
    assert w_out / v_out == pytest.approx(2.0 / 1.1)


@settings(max_examples=300)
@given(v=st.floats(-20, 20), w=st.floats(-20, 20), pv=st.floats(-1.2, 1.2), pw=st.floats(-2, 2),
       dt=st.floats(0.0, 0.2))
def test_acceleration_limits_hold(v: float, w: float, pv: float, pw: float, dt: float) -> None:
    previous = Twist2D(pv, pw)
    out = apply_limits(v, w, previous, dt, LIMITS).twist
    assert abs(out.v_mps - pv) <= LIMITS.max_accel_mps2 * dt + 1e-9
    assert abs(out.w_radps - pw) <= LIMITS.max_ang_accel_radps2 * dt + 1e-9


def test_ramp_down_reaches_zero_within_the_acceleration_limit() -> None:
    command, steps = Twist2D(1.0, 1.5), 0
    while command != Twist2D(0.0, 0.0) and steps < 1000:  # bounded: a ramp that never ends fails below
        nxt = ramp_down(command, 0.01, LIMITS)
        assert abs(nxt.v_mps - command.v_mps) <= 2.0 * 0.01 + 1e-12
        command, steps = nxt, steps + 1
    assert command == Twist2D(0.0, 0.0)
    assert steps == 50  # 1 m/s at 2 m/s^2 in 0.01 s steps


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_commands_never_pass_the_limits(bad: float) -> None:
    with pytest.raises(NonFiniteInputError):
        apply_limits(bad, 0.0, Twist2D(0.0, 0.0), 0.01, LIMITS)
    with pytest.raises(NonFiniteInputError):
        apply_limits(0.0, 0.0, Twist2D(0.0, 0.0), bad, LIMITS)


def test_limits_refuse_nonsense() -> None:
    with pytest.raises(ValueError, match="max_accel_mps2"):
        RoverLimits(max_accel_mps2=0.0)
