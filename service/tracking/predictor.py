"""Where the rover will be when a new command takes effect: a pose predictor over its actuator lag.

This is an extension of the paper, not the paper. Equation (3) takes the robot's posture
``P_c = [x_c, y_c, theta_c]``; (27)-(30) then act on the error it gives. A rover whose wheels follow
their command through a first-order lag of time constant ``T`` (``rover.actuator_lag_s``) acts on
a command about ``T`` after it is sent: fed the pose measured now, the controller corrects an
error the rover has already moved on from, and at a corner, where the error changes fast, it
overshoots one way and then the other. The commands sent over the last ``T`` are known, so where
the rover will be is known too: the posture fed to (3) is the measured one carried forward by
them (a Smith predictor's model of the actuator).

The model: the rover's twist ``(v, w)`` follows the command ``u`` by ``dv/dt = (u - v) / T``. Its
state is kept from the commands actually sent (:func:`lagged_twist`, the exact step with the
command held). Over the horizon ``H`` the last command is held: ``v(s) = u + (v0 - u) exp(-s/T)``,
the heading is exact, ``theta(s) = theta0 + u_w s + (w0 - u_w) T (1 - exp(-s/T))``, and the
position is integrated at the midpoints of :data:`SUBSTEPS` equal steps (:func:`predict_pose`).

``predict_pose`` takes its ``cos`` and ``sin`` (the decays are constants), so that the same code
runs on floats here and on numpy arrays in :mod:`service.tracking.batch`. Pure: no state, no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

#: Midpoint steps over the horizon: at 2.5 rad/s and a 0.4 s horizon, 0.25 rad each.
SUBSTEPS = 4

X = TypeVar("X", float, Any)


@dataclass(frozen=True, slots=True)
class PredictorParams:
    """The actuator's lag ``T`` and the horizon ``H`` predicted over (both s), and the constants
    ``exp(-s/T)`` at the midpoints and at the end of the horizon, computed once."""

    lag_s: float
    horizon_s: float
    midpoint_decays: tuple[float, ...]
    end_decay: float

    @staticmethod
    def of(lag_s: float, horizon_s: float | None = None) -> PredictorParams:
        """``horizon_s`` defaults to the lag itself (the time a command takes to take effect)."""
        if not (math.isfinite(lag_s) and lag_s > 0.0):
            raise ValueError(f"pose predictor: the actuator lag must be > 0 s, got {lag_s!r}")
        horizon = lag_s if horizon_s is None else horizon_s
        if not (math.isfinite(horizon) and horizon >= 0.0):
            raise ValueError(f"pose predictor: the horizon must be >= 0 s, got {horizon!r}")
        h = horizon / SUBSTEPS
        return PredictorParams(lag_s, horizon, tuple(math.exp(-(i + 0.5) * h / lag_s) for i in range(SUBSTEPS)),
                               math.exp(-horizon / lag_s))


def lagged_twist(v_mps: X, w_radps: X, u_v_mps: X, u_w_radps: X, decay: X) -> tuple[X, X]:
    """The model's twist after a step with the command ``u`` held: ``u + (v - u) exp(-dt/T)``;
    ``decay`` is ``exp(-dt/T)``."""
    return u_v_mps + (v_mps - u_v_mps) * decay, u_w_radps + (w_radps - u_w_radps) * decay


def predict_pose(x_m: X, y_m: X, theta_rad: X, v_mps: X, w_radps: X, u_v_mps: X, u_w_radps: X,
                 p: PredictorParams, cos: Callable[[X], X], sin: Callable[[X], X]) -> tuple[X, X, X]:
    """The posture ``p.horizon_s`` from now: from the measured ``(x, y, theta)`` with the model's
    twist ``(v, w)`` now, the command ``u`` held (see the module doc)."""
    h = p.horizon_s / SUBSTEPS
    T = p.lag_s
    dv, dw = v_mps - u_v_mps, w_radps - u_w_radps
    x, y = x_m, y_m
    for i, decay in enumerate(p.midpoint_decays):
        s = (i + 0.5) * h
        v = u_v_mps + dv * decay
        theta = theta_rad + u_w_radps * s + dw * (T * (1.0 - decay))
        x = x + (h * v) * cos(theta)
        y = y + (h * v) * sin(theta)
    theta_end = theta_rad + u_w_radps * p.horizon_s + dw * (T * (1.0 - p.end_decay))
    return x, y, theta_end
