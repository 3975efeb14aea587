"""A trajectory's feed-forward while its time warp ramps (u_ddot != 0): the tangential
acceleration changes the speed, never the turn rate (7), on curves at a general heading,
worked by hand from the chain rule; and a trajectory whose feed-forward is not finite."""

from __future__ import annotations

import math

import pytest

from service.tracking.paths import Circle, Line, TimeWarp, Trajectory
from service.tracking.types import NonFiniteInputError, Pose2D

ORIGIN = Pose2D(0.0, 0.0, 0.0)


@pytest.mark.parametrize("heading", [0.7, 2.5, -2.0])
def test_a_line_under_its_start_ramp_speeds_up_without_turning(heading: float) -> None:
    # du/dt = 1 - exp(-t/tau): v_d = speed (1 - exp(-t/tau)), w_d = 0 however it accelerates.
    reference = Trajectory(Line(1.0, -2.0, heading, 1.5), TimeWarp(tau_s=0.5, tau2_s=0.0, duration_s=None))
    for t in (0.1, 0.3, 1.0):
        state = reference.sample(t, ORIGIN)
        assert state.v_d == pytest.approx(1.5 * (1.0 - math.exp(-t / 0.5)), rel=1e-12)
        assert state.w_d == pytest.approx(0.0, abs=1e-12)
        assert state.pose.theta_rad == pytest.approx(heading, abs=1e-12)


@pytest.mark.parametrize("t", [0.1, 0.3, 1.0])
def test_a_circle_under_its_start_ramp_turns_at_its_rate_times_du_dt(t: float) -> None:
    # Phase rate k per unit u, radius r: v_d = r |k| du/dt and w_d = k du/dt, u_ddot aside.
    reference = Trajectory(Circle(1.0, -1.0, 2.0, 0.3, 0.5), TimeWarp(tau_s=0.5, tau2_s=0.0, duration_s=None))
    u_dot = 1.0 - math.exp(-t / 0.5)
    state = reference.sample(t, ORIGIN)
    assert state.v_d == pytest.approx(2.0 * 0.5 * u_dot, rel=1e-12)
    assert state.w_d == pytest.approx(0.5 * u_dot, rel=1e-12)


def test_a_line_under_its_stop_ramp_slows_down_without_turning() -> None:
    # du/dt = (1 - exp(-(T - t)/tau2)) near the end T = 4 s, no start ramp: decelerating.
    reference = Trajectory(Line(0.0, 0.0, -0.9, 2.0), TimeWarp(tau_s=0.0, tau2_s=0.6, duration_s=4.0))
    for t in (3.0, 3.7, 3.95):
        state = reference.sample(t, ORIGIN)
        assert state.v_d == pytest.approx(2.0 * (1.0 - math.exp(-(4.0 - t) / 0.6)), rel=1e-12)
        assert state.w_d == pytest.approx(0.0, abs=1e-12)


def test_an_endless_trajectory_whose_start_is_not_finite_has_no_goal_either() -> None:
    # A circle of radius 1e200: its point is finite, its feed-forward at the start is not
    # (the speed squared overflows): the first sample is refused, and so is asking its goal.
    reference = Trajectory(Circle(0.0, 0.0, 1e200, 0.0, 1.0), TimeWarp(tau_s=0.0, tau2_s=0.0, duration_s=None))
    with pytest.raises(NonFiniteInputError, match="trajectory sample"):
        reference.sample(0.0, ORIGIN)
    with pytest.raises(NonFiniteInputError, match="trajectory sample"):
        _ = reference.goal
