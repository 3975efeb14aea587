"""The control math against hand-checked cases and its properties (paper eqs. 3, 6-7, 11-16, 27-30)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.tracking.control import (
    BacksteppingController,
    BacksteppingGains,
    DiscretePathController,
    LocalError,
    NeurodynamicController,
    NeurodynamicGains,
    ShuntingParams,
    backstepping,
    desired_angular_velocity,
    desired_forward_velocity,
    discrete_path,
    local_error,
    lyapunov,
    neurodynamic,
    shunting_rate,
    shunting_step,
    start_ramp,
    stop_ramp,
)
from service.tracking.kinematics import integrate_arc
from service.tracking.paths import Line, TimeWarp, Trajectory
from service.tracking.types import NonFiniteInputError, Pose2D

NEURON = ShuntingParams(A=5.0, B=3.0, D=3.0)
GAINS = NeurodynamicGains(k2=5.0, k3=2.0, neuron=NEURON)


def test_local_error_rotates_the_global_error_into_the_robot_frame() -> None:
    # Robot at (1, 2) heading pi/2; desired (2, 3) heading pi: e_x = e_y = 1.
    e = local_error(Pose2D(1.0, 2.0, math.pi / 2), Pose2D(2.0, 3.0, math.pi))
    assert e.e_D == pytest.approx(1.0)
    assert e.e_L == pytest.approx(-1.0)
    assert e.e_theta == pytest.approx(math.pi / 2)


def test_local_error_wraps_the_heading_error() -> None:
    e = local_error(Pose2D(0.0, 0.0, 3.0), Pose2D(0.0, 0.0, -3.0))
    assert e.e_theta == pytest.approx(2 * math.pi - 6.0)


def test_desired_velocities_of_a_circle() -> None:
    # x = 2 cos t, y = 2 sin t at t = 0: speed 2, turn rate 1.
    assert desired_forward_velocity(0.0, 2.0) == pytest.approx(2.0)
    assert desired_angular_velocity(0.0, 2.0, -2.0, 0.0) == pytest.approx(1.0)
    # A point at rest has no turn rate.
    assert desired_angular_velocity(0.0, 0.0, 1.0, 1.0) == 0.0


def test_backstepping_equations_12_13() -> None:
    out = backstepping(LocalError(0.5, 0.2, 0.1), 1.0, 0.3, BacksteppingGains(10.0, 2.0, 4.0))
    assert out.v_c == pytest.approx(5.0 + math.cos(0.1))
    assert out.w_c == pytest.approx(0.3 + 2.0 * 0.2 + 4.0 * math.sin(0.1))


def test_neurodynamic_equations_14_15() -> None:
    out = neurodynamic(LocalError(0.5, 0.2, 0.1), 1.0, 0.3, 0.2, GAINS)
    assert out.v_c == pytest.approx(0.2 + math.cos(0.1))
    assert out.w_c == pytest.approx(0.3 + 5.0 * 0.2 + 2.0 * math.sin(0.1))


def test_discrete_path_equations_27_28() -> None:
    out = discrete_path(LocalError(0.5, 0.2, 0.9), 0.8, 0.0, 0.2, 0.3, GAINS)
    assert out.v_c == pytest.approx(0.2 + 0.8 * math.cos(0.3))
    assert out.w_c == pytest.approx(5.0 * 0.8 * 0.2 + 2.0 * 0.8 * math.sin(0.3))


def test_shunting_step_hand_case() -> None:
    # A=5, B=3, input 1: rate 6, x_inf = 0.5; from 0 over 0.1 s.
    assert shunting_step(0.0, 1.0, NEURON, 0.1) == pytest.approx(0.5 * (1.0 - math.exp(-0.6)))
    # Inhibited: input -2 -> rate 7, x_inf = -6/7.
    assert shunting_step(0.0, -2.0, NEURON, 0.1) == pytest.approx(-6.0 / 7.0 * (1.0 - math.exp(-0.7)))


def test_shunting_step_matches_a_fine_numerical_solution_of_equation_16() -> None:
    x_exact, x_fine = 1.2, 1.2
    u, total_s, substeps = -0.7, 0.5, 50_000
    x_exact = shunting_step(x_exact, u, NEURON, total_s)
    h = total_s / substeps
    for _ in range(substeps):  # classical RK4 on dx/dt = shunting_rate(x, u)
        k1 = shunting_rate(x_fine, u, NEURON)
        k2 = shunting_rate(x_fine + h / 2 * k1, u, NEURON)
        k3 = shunting_rate(x_fine + h / 2 * k2, u, NEURON)
        k4 = shunting_rate(x_fine + h * k3, u, NEURON)
        x_fine += h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert x_exact == pytest.approx(x_fine, abs=1e-12)


def test_shunting_steps_compose() -> None:
    one = shunting_step(0.3, 2.0, NEURON, 0.4)
    two = shunting_step(shunting_step(0.3, 2.0, NEURON, 0.15), 2.0, NEURON, 0.25)
    assert one == pytest.approx(two, abs=1e-14)


@settings(max_examples=300, deadline=None)
@given(
    inputs=st.lists(st.tuples(st.floats(-1e9, 1e9), st.floats(0.0, 1.0)), min_size=1, max_size=60),
    A=st.floats(0.01, 100.0), B=st.floats(0.01, 10.0), D=st.floats(0.01, 10.0),
)
def test_neuron_stays_within_its_bounds(inputs: list[tuple[float, float]], A: float, B: float, D: float) -> None:
    p = ShuntingParams(A=A, B=B, D=D)
    x = 0.0
    for u, dt_s in inputs:
        x = shunting_step(x, u, p, dt_s)
        assert -D - 1e-12 <= x <= B + 1e-12


def test_explicit_euler_would_leave_the_bounds_where_the_exact_step_does_not() -> None:
    # The reason for the exact step: a large error makes (A + f + g) dt > 2.
    x_euler = 0.0 + 0.01 * shunting_rate(0.0, 1000.0, NEURON)
    assert x_euler > NEURON.B
    assert shunting_step(0.0, 1000.0, NEURON, 0.01) <= NEURON.B


def test_ramps_start_at_zero_and_rise() -> None:
    assert start_ramp(0.0, 0.5) == 0.0
    assert start_ramp(0.5, 0.5) == pytest.approx(1.0 - math.exp(-1.0))
    assert stop_ramp(0.0, 0.5) == 0.0
    assert stop_ramp(1.0, 0.5) == pytest.approx(1.0 - math.exp(-2.0))


@settings(max_examples=200, deadline=None)
@given(v_d=st.floats(0.0, 10.0), w_d=st.floats(-5.0, 5.0))
def test_zero_error_gives_pure_feed_forward(v_d: float, w_d: float) -> None:
    zero = LocalError(0.0, 0.0, 0.0)
    for controller in (BacksteppingController(BacksteppingGains(10.0, 2.0, 4.0)),
                       NeurodynamicController(GAINS), DiscretePathController(GAINS)):
        for dt_s in (0.0, 0.01, 0.5):
            out = controller.step(zero, v_d, w_d, dt_s)
            assert out.v_c == pytest.approx(v_d)
            assert out.w_c == pytest.approx(w_d)


def _straight_line_lyapunov_increase(dt_s: float, start: Pose2D, duration_s: float) -> float:
    """The largest one-step increase of V (17) along a closed-loop run on the
    ideal plant, B = D, constant v_d = 1 (no start ramp)."""
    controller = NeurodynamicController(GAINS)
    reference = Trajectory(Line(0.0, 5.0, 0.0, 1.0), TimeWarp(tau_s=0.0, tau2_s=0.0, duration_s=None))
    pose = start
    previous_V: float | None = None
    largest_increase = -math.inf
    for k in range(round(duration_s / dt_s)):
        desired = reference.sample(k * dt_s, pose)
        e = local_error(pose, desired.pose)
        out = controller.step(e, desired.v_d, desired.w_d, dt_s if k else 0.0)
        V = lyapunov(e, controller.v_s, GAINS.k2, NEURON.B)
        if previous_V is not None:
            largest_increase = max(largest_increase, V - previous_V)
        previous_V = V
        pose = integrate_arc(pose, out.v_c, out.w_c, dt_s)
    return largest_increase


def test_lyapunov_function_does_not_increase_on_the_paper_straight_line() -> None:
    start = Pose2D(0.0, 3.2, 0.0)  # the IV-A start
    coarse = _straight_line_lyapunov_increase(0.01, start, 10.0)
    fine = _straight_line_lyapunov_increase(0.001, start, 10.0)
    assert coarse <= 1e-3
    assert fine <= 1e-5
    assert fine <= coarse / 50.0  # the integration error shrinks at least as dt^2


@settings(max_examples=15, deadline=None)
@given(x=st.floats(-3.0, 3.0), y=st.floats(2.0, 8.0), theta=st.floats(-1.4, 1.4))
def test_lyapunov_function_does_not_increase_from_any_start(x: float, y: float, theta: float) -> None:
    """Any increase is integration error: a few 1e-3 at most at 0.01 s, and
    at least 8x smaller at a 4x smaller step (dt^2 would give 16x)."""
    coarse = _straight_line_lyapunov_increase(0.01, Pose2D(x, y, theta), 2.0)
    fine = _straight_line_lyapunov_increase(0.0025, Pose2D(x, y, theta), 2.0)
    assert coarse <= 5e-3
    # Where the coarse increase is itself tiny (under 1e-5, as on the straight line above), the fine one
    # need only be as small; the dt scaling shows where the increase is large enough to measure.
    assert fine <= max(coarse / 8.0, 1e-5)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_inputs_are_rejected(bad: float) -> None:
    with pytest.raises(NonFiniteInputError):
        local_error(Pose2D(bad, 0.0, 0.0), Pose2D(0.0, 0.0, 0.0))
    with pytest.raises(NonFiniteInputError):
        shunting_step(0.0, bad, NEURON, 0.01)
    with pytest.raises(NonFiniteInputError):
        shunting_step(0.0, 1.0, NEURON, bad)


def test_neuron_parameters_must_be_positive() -> None:
    with pytest.raises(ValueError, match="A, B and D must be > 0"):
        ShuntingParams(A=0.0, B=3.0, D=3.0)


@settings(max_examples=200, deadline=None)
@given(
    kind=st.sampled_from(["neurodynamic", "discrete", "backstepping"]),
    poses=st.lists(st.tuples(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4), st.floats(-100.0, 100.0)),
                   min_size=1, max_size=20),
    dt_s=st.floats(0.0, 1.0),
)
def test_all_outputs_are_finite_for_finite_inputs(kind: str, poses: list[tuple[float, float, float]],
                                                  dt_s: float) -> None:
    """Any finite pose sequence (teleporting poses, huge errors, any dt up to 1 s) gives
    finite commands and wheel speeds, with and without the rover's limits."""
    from service.config import ControllerConfig
    from service.tracking.limits import RoverLimits
    from service.tracking.paths import WaypointPath
    from service.tracking.tracker import Tracker

    for limits in (RoverLimits(), RoverLimits(max_speed_mps=1.0, max_wheel_speed_radps=15.0, max_accel_mps2=1.0,
                                              max_ang_accel_radps2=3.0)):
        reference = WaypointPath([(0.0, 0.0), (3.0, 0.0), (3.0, 3.0)], v0_mps=1.0, tau_s=0.5, tau2_m=0.5)
        tracker = Tracker(reference, ControllerConfig(kind=kind).build(), limits)  # type: ignore[arg-type]
        for index, (x, y, theta) in enumerate(poses):
            step = tracker.step(index * dt_s, Pose2D(x, y, theta), index * dt_s)
            values = (step.v_c_mps, step.w_c_radps, step.v_c_raw_mps, step.w_c_raw_radps,
                      step.wheels.left_radps, step.wheels.right_radps, step.e_D_m, step.e_L_m, step.e_theta_rad)
            assert all(math.isfinite(value) for value in values), step
