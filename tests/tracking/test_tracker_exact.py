"""One tracker step end to end with numbers worked by hand, the measured dt, and the
value types' guards (wrap, finite checks)."""

from __future__ import annotations

import math

import pytest

from service.tracking.control import (
    BacksteppingController,
    BacksteppingGains,
    NeurodynamicController,
    NeurodynamicGains,
    ShuntingParams,
    local_error,
    shunting_step,
)
from service.tracking.limits import RoverLimits, apply_limits
from service.tracking.paths import Line, TimeWarp, Trajectory
from service.tracking.tracker import Tracker
from service.tracking.types import NonFiniteInputError, Pose2D, Twist2D, require_finite, wrap_angle_rad

GAINS = NeurodynamicGains(k2=5.0, k3=2.0, neuron=ShuntingParams(A=5.0, B=3.0, D=3.0))


def line_reference() -> Trajectory:
    # x_d = t, y_d = 0, heading 0, v_d = 1, w_d = 0.
    return Trajectory(Line(0.0, 0.0, 0.0, 1.0), TimeWarp(tau_s=0.0, tau2_s=0.0, duration_s=None))


def test_a_backstepping_step_by_hand() -> None:
    tracker = Tracker(line_reference(), BacksteppingController(BacksteppingGains(2.0, 3.0, 4.0)), RoverLimits())
    # Robot at (-0.5, 0.2) heading 0 at t = 1: e_D = 1.5, e_L = -0.2, e_theta = 0.
    step = tracker.step(1.0, Pose2D(-0.5, 0.2, 0.0), 123.0)
    assert (step.e_D_m, step.e_L_m, step.e_theta_rad) == pytest.approx((1.5, -0.2, 0.0))
    assert step.v_c_mps == pytest.approx(2.0 * 1.5 + 1.0)
    assert step.w_c_radps == pytest.approx(3.0 * 1.0 * -0.2)
    assert (step.v_c_raw_mps, step.w_c_raw_radps) == (step.v_c_mps, step.w_c_radps)
    # (25)-(26) in NED with R = 0.1, D_w = 0.5: left (v + 0.25 w) / 0.1, right (v - 0.25 w) / 0.1.
    assert step.wheels.left_radps == pytest.approx((4.0 - 0.15) / 0.1)
    assert step.wheels.right_radps == pytest.approx((4.0 + 0.15) / 0.1)
    assert step.t_s == 1.0 and step.dt_s == 0.0 and step.pose_measured_monotonic_s == 123.0
    assert (step.desired.x_m, step.desired.y_m) == pytest.approx((1.0, 0.0))
    assert step.v_d_mps == pytest.approx(1.0) and step.w_d_radps == pytest.approx(0.0)
    assert step.limited_by == () and not step.finished and step.controller == "backstepping"


def test_the_tracker_integrates_with_the_measured_dt() -> None:
    tracker = Tracker(line_reference(), NeurodynamicController(GAINS), RoverLimits())
    first = tracker.step(2.0, Pose2D(1.0, 0.0, 0.0), 0.0)  # e_D = 1 at t = 2
    assert first.dt_s == 0.0 and first.v_s_mps == 0.0
    second = tracker.step(2.25, Pose2D(2.25, 0.0, 0.0), 0.25)
    assert second.dt_s == 0.25
    assert second.v_s_mps == pytest.approx(shunting_step(0.0, 1.0, GAINS.neuron, 0.25))
    third = tracker.step(2.25, Pose2D(2.25, 0.0, 0.0), 0.25)  # the same time again: dt 0
    assert third.dt_s == 0.0 and third.v_s_mps == second.v_s_mps


def test_the_limits_act_on_the_command_from_the_last_one_sent() -> None:
    limits = RoverLimits(max_accel_mps2=1.0)
    tracker = Tracker(line_reference(), BacksteppingController(BacksteppingGains(2.0, 3.0, 4.0)), limits)
    first = tracker.step(0.0, Pose2D(-1.0, 0.0, 0.0), 0.0)  # raw v = 3; from rest with dt 0: held at 0
    assert first.v_c_raw_mps == pytest.approx(3.0) and first.v_c_mps == 0.0
    assert first.limited_by == ("max_accel",)
    second = tracker.step(0.5, Pose2D(-1.0, 0.0, 0.0), 0.5)  # 0.5 s at 1 m/s^2 from 0
    assert second.v_c_mps == pytest.approx(0.5)
    assert tracker.last_command.v_mps == pytest.approx(0.5) and tracker.last_command.w_radps == 0.0


def test_time_going_back_is_refused_and_changes_nothing() -> None:
    tracker = Tracker(line_reference(), NeurodynamicController(GAINS), RoverLimits())
    tracker.step(1.0, Pose2D(0.0, 0.0, 0.0), 0.0)
    with pytest.raises(ValueError, match=r"time went back by 0\.5"):
        tracker.step(0.5, Pose2D(0.0, 0.0, 0.0), 0.0)
    assert tracker.step(1.5, Pose2D(0.0, 0.0, 0.0), 0.0).dt_s == 0.5


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_a_non_finite_pose_or_time_is_refused(bad: float) -> None:
    tracker = Tracker(line_reference(), NeurodynamicController(GAINS), RoverLimits())
    with pytest.raises(NonFiniteInputError, match="tracker step"):
        tracker.step(0.0, Pose2D(0.0, bad, 0.0), 0.0)
    with pytest.raises(NonFiniteInputError, match="t_s"):
        tracker.step(bad, Pose2D(0.0, 0.0, 0.0), 0.0)
    assert tracker.step(0.0, Pose2D(0.0, 0.0, 0.0), 0.0).dt_s == 0.0  # still the first step


@pytest.mark.parametrize(("angle", "wrapped"), [
    (0.0, 0.0), (1.0, 1.0), (-1.0, -1.0), (math.pi, -math.pi), (-math.pi, -math.pi),
    (3 * math.pi / 2, -math.pi / 2), (-3 * math.pi / 2, math.pi / 2), (7.0, 7.0 - 2 * math.pi),
    (-20.0, -20.0 + 6 * math.pi),
])
def test_wrap_angle_into_minus_pi_to_pi(angle: float, wrapped: float) -> None:
    assert wrap_angle_rad(angle) == pytest.approx(wrapped, abs=1e-12)


def test_require_finite_names_only_the_bad_values() -> None:
    with pytest.raises(NonFiniteInputError, match=r"^here: non-finite input b=nan, d=-inf$"):
        require_finite("here", "a b c d", 1.0, math.nan, 2.0, -math.inf)
    require_finite("here", "a b", 1e308, 1e308)  # the sum overflows; each value is finite
    require_finite("here", "a", 0.0)


def test_require_finite_refuses_a_call_whose_names_do_not_match_its_values() -> None:
    # A miscounted call must not let the NaN through unnamed.
    with pytest.raises(ValueError, match="zip"):
        require_finite("here", "a", 1.0, math.nan)


def test_finite_values_whose_sum_overflows_are_not_refused() -> None:
    """The hot path's checks sum their inputs first; an overflowing sum of finite values is no error."""
    far = Pose2D(1e308, 1e308, 0.0)
    e = local_error(far, far)
    assert (e.e_D, e.e_L, e.e_theta) == (0.0, 0.0, 0.0)
    limits = RoverLimits(max_speed_mps=1.0, max_turn_rate_radps=1.0, max_wheel_speed_radps=100.0,
                         max_accel_mps2=1.0, max_ang_accel_radps2=1.0, wheel_radius_m=0.1, track_width_m=0.5)
    twist = apply_limits(1e308, 1e308, Twist2D(0.0, 0.0), 0.01, limits).twist
    assert abs(twist.v_mps) <= 0.01 and abs(twist.w_radps) <= 0.01  # within one step's acceleration
