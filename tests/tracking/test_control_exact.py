"""The control math at general values against numbers worked out by hand: the neuron's
rate and bounds, its parameters, the controllers' state and reset, the ramps, and the
Lyapunov function's value (17)."""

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
    desired_angular_velocity,
    desired_forward_velocity,
    f,
    g,
    local_error,
    lyapunov,
    shunting_rate,
    shunting_step,
    start_ramp,
    stop_ramp,
)
from service.tracking.types import NonFiniteInputError, Pose2D

NEURON = ShuntingParams(A=5.0, B=3.0, D=2.0)  # B != D: a swapped bound shows
GAINS = NeurodynamicGains(k2=5.0, k3=2.0, neuron=NEURON)
ZERO = LocalError(0.0, 0.0, 0.0)


# --- (11)/(16): the neuron ----------------------------------------------------------


def test_excitation_and_inhibition_are_the_positive_and_negative_parts() -> None:
    assert (f(2.5), f(0.25), f(0.0), f(-0.25), f(-2.5)) == (2.5, 0.25, 0.0, 0.0, 0.0)
    assert (g(2.5), g(0.25), g(0.0), g(-0.25), g(-2.5)) == (0.0, 0.0, 0.0, 0.25, 2.5)


def test_shunting_rate_at_a_state_away_from_rest() -> None:
    # -A x + (B - x) f(u) - (D + x) g(u), A=5, B=3, D=2, x = 0.5
    assert shunting_rate(0.5, 2.0, NEURON) == pytest.approx(-2.5 + 2.5 * 2.0)
    assert shunting_rate(0.5, -1.5, NEURON) == pytest.approx(-2.5 - 2.5 * 1.5)
    assert shunting_rate(-0.4, 0.0, NEURON) == pytest.approx(2.0)
    assert shunting_rate(-0.4, -1.0, NEURON) == pytest.approx(2.0 - 1.6)


def test_shunting_step_settles_at_the_bound_it_is_driven_to() -> None:
    # For a held input the fixed point is (B f - D g) / (A + f + g).
    assert shunting_step(0.7, 3.0, NEURON, 100.0) == pytest.approx(9.0 / 8.0)
    assert shunting_step(0.7, -3.0, NEURON, 100.0) == pytest.approx(-6.0 / 8.0)
    assert shunting_step(0.7, 0.0, NEURON, 100.0) == pytest.approx(0.0, abs=1e-12)
    # A huge input drives it to B (excitation) or -D (inhibition), never past.
    assert shunting_step(0.0, 1e9, NEURON, 1.0) == pytest.approx(3.0)
    assert shunting_step(0.0, -1e9, NEURON, 1.0) == pytest.approx(-2.0)


def test_shunting_step_from_a_nonzero_state_with_zero_input_decays_at_A() -> None:
    assert shunting_step(0.8, 0.0, NEURON, 0.1) == pytest.approx(0.8 * math.exp(-0.5))
    assert shunting_step(0.8, 0.0, NEURON, 0.0) == 0.8


def test_shunting_step_refuses_a_negative_dt() -> None:
    with pytest.raises(ValueError, match="dt_s must be >= 0"):
        shunting_step(0.0, 1.0, NEURON, -0.01)


@pytest.mark.parametrize("field", ["A", "B", "D"])
@pytest.mark.parametrize("value", [0.0, -1.0])
def test_every_neuron_parameter_must_be_positive(field: str, value: float) -> None:
    values = {"A": 5.0, "B": 3.0, "D": 3.0, field: value}
    with pytest.raises(ValueError, match=f"A, B and D must be > 0, got .*{field}={value}"):
        ShuntingParams(**values)


@pytest.mark.parametrize("field", ["A", "B", "D"])
@pytest.mark.parametrize("value", [math.nan, math.inf])
def test_every_neuron_parameter_must_be_finite(field: str, value: float) -> None:
    values = {"A": 5.0, "B": 3.0, "D": 3.0, field: value}
    with pytest.raises(NonFiniteInputError, match=f"{field}="):
        ShuntingParams(**values)


def test_small_positive_neuron_parameters_are_accepted() -> None:
    p = ShuntingParams(A=1e-6, B=1e-6, D=1e-6)
    assert (p.A, p.B, p.D) == (1e-6, 1e-6, 1e-6)


# --- (3), (6)-(7) at general values -------------------------------------------------------


def test_local_error_at_a_general_heading() -> None:
    # Robot at (1, -2) heading 0.3 rad; desired (4, 2) heading -2.9: global error (3, 4).
    e = local_error(Pose2D(1.0, -2.0, 0.3), Pose2D(4.0, 2.0, -2.9))
    c, s = math.cos(0.3), math.sin(0.3)
    assert e.e_D == pytest.approx(3.0 * c + 4.0 * s)
    assert e.e_L == pytest.approx(-3.0 * s + 4.0 * c)
    assert e.e_theta == pytest.approx(-3.2 + 2.0 * math.pi)


def test_desired_velocities_at_general_values() -> None:
    assert desired_forward_velocity(-3.0, 4.0) == pytest.approx(5.0)
    # (x' y'' - y' x'') / (x'^2 + y'^2) = (1 * -1 - 2 * 3) / 5
    assert desired_angular_velocity(1.0, 2.0, 3.0, -1.0) == pytest.approx(-7.0 / 5.0)
    assert desired_angular_velocity(0.0, 0.0, 3.0, -1.0) == 0.0


# --- the ramps ------------------------------------------------------------------------


def test_start_ramp_at_general_values() -> None:
    assert start_ramp(0.3, 0.2) == pytest.approx(1.0 - math.exp(-1.5))
    assert start_ramp(-1.0, 0.2) == 0.0  # before the start: at rest
    assert start_ramp(0.0, 0.0) == 1.0 and start_ramp(0.3, -1.0) == 1.0  # no ramp


def test_stop_ramp_at_general_values() -> None:
    assert stop_ramp(0.3, 0.2) == pytest.approx(1.0 - math.exp(-1.5))
    assert stop_ramp(-0.5, 0.2) == 0.0  # past the stop: stay stopped
    assert stop_ramp(0.0, 0.0) == 1.0 and stop_ramp(0.3, -1.0) == 1.0


# --- the controllers' state ---------------------------------------------------------------


def test_neurodynamic_neuron_starts_at_rest_and_holds_the_previous_input() -> None:
    controller = NeurodynamicController(GAINS)
    # A first step with a dt: nothing was held, so the neuron stays at rest.
    out = controller.step(LocalError(1.0, 0.2, 0.1), 0.5, 0.1, 0.1)
    assert out.v_s == 0.0 and controller.v_s == 0.0
    assert out.v_c == pytest.approx(0.5 * math.cos(0.1))
    assert out.w_c == pytest.approx(0.1 + 5.0 * 0.5 * 0.2 + 2.0 * 0.5 * math.sin(0.1))
    # The next step advances v_s with the held e_D = 1.0, not with this step's e_D.
    out = controller.step(LocalError(-0.4, 0.0, 0.0), 0.5, 0.0, 0.1)
    expected = shunting_step(0.0, 1.0, NEURON, 0.1)
    assert out.v_s == pytest.approx(expected) and expected > 0.0
    assert out.v_c == pytest.approx(expected + 0.5)
    out = controller.step(ZERO, 0.0, 0.0, 0.2)
    assert out.v_s == pytest.approx(shunting_step(expected, -0.4, NEURON, 0.2))


def test_discrete_controller_neurons_start_at_rest_and_hold_the_previous_input() -> None:
    controller = DiscretePathController(GAINS)
    out = controller.step(LocalError(1.0, 0.2, 0.6), 0.5, 0.0, 0.1)
    assert out.v_s == 0.0 and out.beta == 0.0
    assert out.v_c == pytest.approx(0.5) and out.w_c == pytest.approx(5.0 * 0.5 * 0.2)
    out = controller.step(LocalError(0.0, 0.0, -0.3), 0.5, 0.0, 0.1)
    v_s, beta = shunting_step(0.0, 1.0, NEURON, 0.1), shunting_step(0.0, 0.6, NEURON, 0.1)
    assert out.v_s == pytest.approx(v_s) and out.beta == pytest.approx(beta)
    assert out.v_c == pytest.approx(v_s + 0.5 * math.cos(beta))
    assert out.w_c == pytest.approx(2.0 * 0.5 * math.sin(beta))
    out = controller.step(ZERO, 0.5, 0.0, 0.1)
    assert out.beta == pytest.approx(shunting_step(beta, -0.3, NEURON, 0.1))


@pytest.mark.parametrize("make", [NeurodynamicController, DiscretePathController])
def test_reset_forgets_the_neurons_and_the_held_inputs(make: type[NeurodynamicController]) -> None:
    controller = make(GAINS)
    for _ in range(20):
        controller.step(LocalError(1.0, 0.5, 0.8), 1.0, 0.0, 0.05)
    assert controller.v_s > 0.1
    controller.reset()
    assert controller.v_s == 0.0
    # Zero error after the reset: no phantom held error drives the neurons.
    out = controller.step(ZERO, 0.7, 0.2, 0.05)
    assert out.v_s == 0.0
    assert out.v_c == pytest.approx(0.7) and out.w_c == pytest.approx(0.2)
    if isinstance(controller, DiscretePathController):
        assert out.beta == 0.0 and controller.beta == 0.0
    out = controller.step(ZERO, 0.7, 0.2, 0.05)
    assert out.v_s == 0.0


def test_backstepping_controller_is_stateless_and_reset_changes_nothing() -> None:
    controller = BacksteppingController(BacksteppingGains(10.0, 2.0, 4.0))
    e = LocalError(0.5, 0.2, 0.1)
    first = controller.step(e, 1.0, 0.3, 0.0)
    controller.reset()
    again = controller.step(e, 1.0, 0.3, 0.5)
    assert (first.v_c, first.w_c) == (again.v_c, again.w_c)
    assert first.v_s is None and first.beta is None


# --- (17): the Lyapunov function's value ------------------------------------------------------


def test_lyapunov_function_is_zero_at_zero_error_with_the_neuron_at_rest() -> None:
    assert lyapunov(ZERO, 0.0, 5.0, 3.0) == 0.0


def test_lyapunov_function_hand_values_term_by_term() -> None:
    # (e_D^2 + e_L^2)/2 + (1 - cos e_theta)/k2 + v_s^2/(2B), k2 = 5, B = 3
    assert lyapunov(LocalError(0.3, 0.4, 0.0), 0.0, 5.0, 3.0) == pytest.approx(0.125)
    assert lyapunov(LocalError(0.0, 0.0, math.pi / 2), 0.0, 5.0, 3.0) == pytest.approx(0.2)
    assert lyapunov(LocalError(0.0, 0.0, math.pi), 0.0, 4.0, 3.0) == pytest.approx(0.5)
    assert lyapunov(ZERO, 0.6, 5.0, 3.0) == pytest.approx(0.06)
    assert lyapunov(LocalError(0.3, 0.4, math.pi / 2), 0.6, 5.0, 3.0) == pytest.approx(0.385)


@settings(max_examples=300, deadline=None)
@given(e_D=st.floats(-1e3, 1e3), e_L=st.floats(-1e3, 1e3), e_theta=st.floats(-math.pi, math.pi),
       v_s=st.floats(-10.0, 10.0), k2=st.floats(0.01, 100.0), B=st.floats(0.01, 10.0))
def test_lyapunov_function_is_never_negative_and_zero_only_at_zero(e_D: float, e_L: float, e_theta: float,
                                                                   v_s: float, k2: float, B: float) -> None:
    V = lyapunov(LocalError(e_D, e_L, e_theta), v_s, k2, B)
    assert V >= 0.0
    if max(abs(e_D), abs(e_L), abs(v_s), abs(e_theta)) >= 1e-6:  # (below, the squares underflow)
        assert V > 0.0
