"""The tracking controllers of Yang, Zhu, Yuan and Meng, equation by equation.

Pure math, no I/O and no globals: gains are frozen values, every step takes the
measured ``dt_s``. Symbols are the paper's: ``e_D, e_L, e_theta`` the local
error (3), ``v_d, w_d`` the desired velocities, ``v_s`` the shunting neuron of
(16)/(29), ``beta`` the heading neuron of (30).

The frame is local NED (see :mod:`service.tracking.types`); the equations hold
unchanged in it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

from service.tracking.types import Pose2D, require_finite, wrap_angle_rad

# --- (3): the local tracking error ------------------------------------------------


@dataclass(slots=True)
class LocalError:
    """``E_p = [e_D, e_L, e_theta]`` of (3): errors along the driving direction,
    lateral to it, and in heading, of the desired posture seen from the robot."""

    e_D: float
    e_L: float
    e_theta: float


def local_error(current: Pose2D, desired: Pose2D) -> LocalError:
    """Equation (3): rotate the global error ``[x_d - x_c, y_d - y_c]`` into the
    robot's frame; the heading error is wrapped into [-pi, pi).

    (Extension: on a planned waypoint path the tracker gives ``current`` as the posture
    predicted over the rover's actuator lag, :mod:`service.tracking.predictor`.)"""
    if not math.isfinite(current.x_m + current.y_m + current.theta_rad + desired.x_m + desired.y_m
                         + desired.theta_rad):  # (the check inlined: this runs every step)
        require_finite("local_error (3)", "x_c y_c theta_c x_d y_d theta_d",
                       current.x_m, current.y_m, current.theta_rad, desired.x_m, desired.y_m, desired.theta_rad)
    e_x = desired.x_m - current.x_m
    e_y = desired.y_m - current.y_m
    cos_c = math.cos(current.theta_rad)
    sin_c = math.sin(current.theta_rad)
    # (Positional: a class called with keywords costs several times as much in CPython, and this
    # runs every step.)
    return LocalError(cos_c * e_x + sin_c * e_y,  # e_D
                      -sin_c * e_x + cos_c * e_y,  # e_L
                      wrap_angle_rad(desired.theta_rad - current.theta_rad))  # e_theta


# --- (6)-(7): desired velocities of a trajectory ----------------------------------


def desired_forward_velocity(xd_dot: float, yd_dot: float) -> float:
    """Equation (6): ``v_d = sqrt(xd_dot^2 + yd_dot^2)``."""
    return math.hypot(xd_dot, yd_dot)


def desired_angular_velocity(xd_dot: float, yd_dot: float, xd_ddot: float, yd_ddot: float) -> float:
    """Equation (7), the curvature times the speed of the desired point:
    ``w_d = (xd_dot yd_ddot - yd_dot xd_ddot) / (xd_dot^2 + yd_dot^2)``.

    The paper prints the numerator as ``yd_dot xd_dot - xd_ddot yd_dot``, a
    typesetting slip; this is the derivative of ``atan2(yd_dot, xd_dot)``.
    A desired point at rest has no defined turn rate: 0 is returned.
    """
    speed_sq = xd_dot * xd_dot + yd_dot * yd_dot
    if speed_sq == 0.0:
        return 0.0
    return (xd_dot * yd_ddot - yd_dot * xd_ddot) / speed_sq


# --- (11): the shunting neuron and its exact step -----------------------------------


@dataclass(frozen=True, slots=True)
class ShuntingParams:
    """``A`` passive decay rate, ``B`` upper bound, ``D`` lower bound (magnitude) of (11).

    The Lyapunov proof of (17)-(23) needs ``B == D``.
    """

    A: float
    B: float
    D: float

    def __post_init__(self) -> None:
        require_finite("ShuntingParams", "A B D", self.A, self.B, self.D)
        if not (self.A > 0.0 and self.B > 0.0 and self.D > 0.0):
            raise ValueError(f"ShuntingParams: A, B and D must be > 0, got A={self.A}, B={self.B}, D={self.D}")


def f(x: float) -> float:
    """Linear-above-threshold excitation ``f(x) = max(x, 0)`` of (16)."""
    return x if x > 0.0 else 0.0


def g(x: float) -> float:
    """Inhibition ``g(x) = max(-x, 0)`` of (16)."""
    return -x if x < 0.0 else 0.0


def shunting_rate(x: float, u: float, p: ShuntingParams) -> float:
    """The right-hand side of (16)/(29)/(30): ``-A x + (B - x) f(u) - (D + x) g(u)``."""
    return -p.A * x + (p.B - x) * f(u) - (p.D + x) * g(u)


def shunting_step(x: float, u: float, p: ShuntingParams, dt_s: float) -> float:
    """Advance a shunting neuron exactly over ``dt_s`` with its input ``u`` held.

    For a fixed input (11) is linear in ``x``:
    ``dx/dt = -(A + f + g) x + (B f - D g)``, so
    ``x(t + dt) = x_inf + (x - x_inf) exp(-(A + f + g) dt)`` with
    ``x_inf = (B f - D g) / (A + f + g)``. ``x_inf`` lies in ``[-D, B]`` and the
    step moves ``x`` toward it without overshoot, so the state stays in
    ``[-D, B]`` for every ``dt`` and every input (explicit Euler does not).
    """
    if not math.isfinite(x + u + dt_s):  # (the check inlined: this runs every step)
        require_finite("shunting_step", "x u dt_s", x, u, dt_s)
    if dt_s < 0.0:
        raise ValueError(f"shunting_step: dt_s must be >= 0, got {dt_s}")
    excitation = u if u > 0.0 else 0.0  # f(u), inlined on the hot path
    inhibition = -u if u < 0.0 else 0.0  # g(u)
    rate = p.A + excitation + inhibition
    x_inf = (p.B * excitation - p.D * inhibition) / rate
    return x_inf + (x - x_inf) * math.exp(-rate * dt_s)


# --- start and stop ramps of the desired speed (III-A and V) ------------------------


def start_ramp(t_s: float, tau_s: float) -> float:
    """``1 - exp(-t / tau)``: the factor that brings ``v_d`` up from zero at the start."""
    if tau_s <= 0.0:
        return 1.0
    return 1.0 - math.exp(-max(t_s, 0.0) / tau_s)


def stop_ramp(s_m: float, tau2_m: float) -> float:
    """``1 - exp(-s / tau2)``, ``s`` the distance to the stop: brings ``v_d`` down to
    zero at the stop. (The paper prints ``exp(s / tau2)``, which would be negative.)"""
    if tau2_m <= 0.0:
        return 1.0
    return 1.0 - math.exp(-max(s_m, 0.0) / tau2_m)


# --- the controllers ----------------------------------------------------------------


@dataclass(slots=True)
class ControlOutput:
    v_c: float
    w_c: float
    #: Neuron states at the time of this output (None where the controller has none).
    v_s: float | None = None
    beta: float | None = None


class Controller(Protocol):
    """One tracking controller: local error and desired velocities in, ``v_c, w_c`` out."""

    name: str

    def step(self, e: LocalError, v_d: float, w_d: float, dt_s: float) -> ControlOutput:
        """``dt_s`` is the measured time since the previous step (0 on the first)."""
        ...

    def reset(self) -> None: ...


@dataclass(frozen=True, slots=True)
class BacksteppingGains:
    c1: float
    c2: float
    c3: float


def backstepping(e: LocalError, v_d: float, w_d: float, k: BacksteppingGains) -> ControlOutput:
    """Equations (12)-(13):
    ``v_c = c1 e_D + v_d cos e_theta``, ``w_c = w_d + c2 v_d e_L + c3 v_d sin e_theta``."""
    v_c = k.c1 * e.e_D + v_d * math.cos(e.e_theta)
    w_c = w_d + k.c2 * v_d * e.e_L + k.c3 * v_d * math.sin(e.e_theta)
    return ControlOutput(v_c, w_c)


@dataclass(frozen=True, slots=True)
class NeurodynamicGains:
    k2: float
    k3: float
    neuron: ShuntingParams


def neurodynamic(e: LocalError, v_d: float, w_d: float, v_s: float, k: NeurodynamicGains) -> ControlOutput:
    """Equations (14)-(15): ``v_c = v_s + v_d cos e_theta``,
    ``w_c = w_d + k2 v_d e_L + k3 v_d sin e_theta``; ``v_s`` from (16)."""
    v_c = v_s + v_d * math.cos(e.e_theta)
    w_c = w_d + k.k2 * v_d * e.e_L + k.k3 * v_d * math.sin(e.e_theta)
    return ControlOutput(v_c, w_c, v_s)


def discrete_path(e: LocalError, v_r: float, w_d: float, v_s: float, beta: float,
                  k: NeurodynamicGains) -> ControlOutput:
    """Equations (27)-(28): ``v_c = v_s + v_r cos beta``,
    ``w_c = w_d + k2 v_r e_L + k3 v_r sin beta``; ``v_s`` from (29), ``beta`` from (30).

    ``v_r`` is the ramped desired speed (start and stop ramps of section V).
    The paper writes ``v_d`` in the last term of (28); with the ramps, using
    ``v_r`` there too lets the turn rate come down to zero at the stop.
    """
    v_c = v_s + v_r * math.cos(beta)
    w_c = w_d + k.k2 * v_r * e.e_L + k.k3 * v_r * math.sin(beta)
    return ControlOutput(v_c, w_c, v_s, beta)


class BacksteppingController:
    """The baseline (12)-(13); stateless."""

    name = "backstepping"

    def __init__(self, gains: BacksteppingGains) -> None:
        self.gains = gains

    def step(self, e: LocalError, v_d: float, w_d: float, dt_s: float) -> ControlOutput:
        return backstepping(e, v_d, w_d, self.gains)

    def reset(self) -> None:
        pass


class NeurodynamicController:
    """(14)-(16). The neuron ``v_s`` starts at rest and is advanced over each
    measured step with the input of the previous step held (zero-order hold),
    so the output at time t uses the state at time t."""

    name = "neurodynamic"

    def __init__(self, gains: NeurodynamicGains) -> None:
        self.gains = gains
        self.v_s = 0.0
        self._e_D_held = 0.0

    def step(self, e: LocalError, v_d: float, w_d: float, dt_s: float) -> ControlOutput:
        self.v_s = shunting_step(self.v_s, self._e_D_held, self.gains.neuron, dt_s)
        self._e_D_held = e.e_D
        return neurodynamic(e, v_d, w_d, self.v_s, self.gains)

    def reset(self) -> None:
        self.v_s = 0.0
        self._e_D_held = 0.0


class DiscretePathController:
    """(27)-(30): a second neuron ``beta`` driven by ``e_theta`` takes its place,
    so heading jumps at the corners of a polyline give no velocity jumps."""

    name = "discrete"

    def __init__(self, gains: NeurodynamicGains) -> None:
        self.gains = gains
        self.v_s = 0.0
        self.beta = 0.0
        self._e_D_held = 0.0
        self._e_theta_held = 0.0

    def step(self, e: LocalError, v_d: float, w_d: float, dt_s: float) -> ControlOutput:
        self.v_s = shunting_step(self.v_s, self._e_D_held, self.gains.neuron, dt_s)
        self.beta = shunting_step(self.beta, self._e_theta_held, self.gains.neuron, dt_s)
        self._e_D_held = e.e_D
        self._e_theta_held = e.e_theta
        return discrete_path(e, v_d, w_d, self.v_s, self.beta, self.gains)

    def reset(self) -> None:
        self.v_s = 0.0
        self.beta = 0.0
        self._e_D_held = 0.0
        self._e_theta_held = 0.0


def lyapunov(e: LocalError, v_s: float, k2: float, B: float) -> float:
    """The Lyapunov function candidate (17):
    ``V = (e_D^2 + e_L^2)/2 + (1 - cos e_theta)/k2 + v_s^2 / (2B)``."""
    return 0.5 * (e.e_D**2 + e.e_L**2) + (1.0 - math.cos(e.e_theta)) / k2 + v_s**2 / (2.0 * B)
