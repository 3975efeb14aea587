"""Reference generation: the desired posture ``P_d(t)`` (5) and ``v_d, w_d``.

Two kinds of reference:

- :class:`Trajectory`: a smooth parametric curve ``(x(u), y(u))`` followed in
  time. The curve's own parameter ``u`` is warped by the start ramp
  ``1 - exp(-t/tau)`` of section III-A (and, when a duration is given, a stop
  ramp ``1 - exp(-(T - t)/tau2)``), so the desired point starts and ends at
  rest; ``v_d, w_d`` come from the chain rule and (6)-(7).
- :class:`WaypointPath`: a polyline, the paper's "discrete path" of section V.
  The desired point advances along the segments at the ramped speed
  ``v_r = v0 (1 - exp(-t/tau)) (1 - exp(-s/tau2))``, ``s`` the distance left to
  the stop; its heading jumps at each corner and ``w_d = 0``.

Every reference knows when it is finished.
"""

from __future__ import annotations

import ast
import bisect
import itertools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from service.tracking.control import desired_angular_velocity, desired_forward_velocity, start_ramp, stop_ramp
from service.tracking.geometry import Polyline
from service.tracking.speed_profile import (
    CornerPiece,
    ProfileLimits,
    influence_m,
    lead_factor,
    piece_speed_cap_mps,
    planned_speed_mps,
    smoothed_pieces,
    smoothed_speed_mps,
)
from service.tracking.types import Pose2D, require_finite


@dataclass(slots=True)
class DesiredState:
    pose: Pose2D
    v_d: float
    w_d: float
    #: The desired point has reached the end of the reference.
    finished: bool
    #: Distance from the desired point to the end along the reference, when known.
    remaining_m: float | None = None


class Reference(Protocol):
    kind: str

    def sample(self, t_s: float, robot: Pose2D) -> DesiredState:
        """The desired state at tracking time ``t_s`` (monotonic, non-decreasing)."""
        ...

    @property
    def goal(self) -> Pose2D:
        """Where the reference ends (its final desired posture)."""
        ...


# --- parametric curves ----------------------------------------------------------------


class Curve(Protocol):
    """A plane curve ``(x(u), y(u))`` with its first and second derivatives in ``u``."""

    def position(self, u: float) -> tuple[float, float]: ...

    def derivatives(self, u: float) -> tuple[float, float, float, float]:
        """``(x', y', x'', y'')`` at ``u``."""
        ...


@dataclass(frozen=True, slots=True)
class Line:
    """A straight line from ``(x0, y0)`` along ``heading`` at ``speed`` per unit ``u``."""

    x0_m: float
    y0_m: float
    heading_rad: float
    speed_mps: float

    def position(self, u: float) -> tuple[float, float]:
        return (self.x0_m + self.speed_mps * u * math.cos(self.heading_rad),
                self.y0_m + self.speed_mps * u * math.sin(self.heading_rad))

    def derivatives(self, u: float) -> tuple[float, float, float, float]:
        return (self.speed_mps * math.cos(self.heading_rad), self.speed_mps * math.sin(self.heading_rad), 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class Circle:
    """A circle about ``(cx, cy)`` of ``radius``, starting at angle ``phase0`` and
    turning at ``rate`` per unit ``u`` (positive: from +x toward +y)."""

    cx_m: float
    cy_m: float
    radius_m: float
    phase0_rad: float
    rate_radps: float

    def position(self, u: float) -> tuple[float, float]:
        phase = self.phase0_rad + self.rate_radps * u
        return (self.cx_m + self.radius_m * math.cos(phase), self.cy_m + self.radius_m * math.sin(phase))

    def derivatives(self, u: float) -> tuple[float, float, float, float]:
        phase = self.phase0_rad + self.rate_radps * u
        r, k = self.radius_m, self.rate_radps
        return (-r * k * math.sin(phase), r * k * math.cos(phase),
                -r * k * k * math.cos(phase), -r * k * k * math.sin(phase))


class NumericCurve:
    """Any curve given as two functions of ``u``; derivatives by central differences."""

    _H1 = 1e-5
    _H2 = 1e-4

    def __init__(self, x_of_u: Callable[[float], float], y_of_u: Callable[[float], float]) -> None:
        self._x = x_of_u
        self._y = y_of_u

    def position(self, u: float) -> tuple[float, float]:
        return (self._x(u), self._y(u))

    def derivatives(self, u: float) -> tuple[float, float, float, float]:
        h1, h2 = self._H1, self._H2
        dx = (self._x(u + h1) - self._x(u - h1)) / (2 * h1)
        dy = (self._y(u + h1) - self._y(u - h1)) / (2 * h1)
        ddx = (self._x(u + h2) - 2 * self._x(u) + self._x(u - h2)) / (h2 * h2)
        ddy = (self._y(u + h2) - 2 * self._y(u) + self._y(u - h2)) / (h2 * h2)
        return (dx, dy, ddx, ddy)


def figure_eight(cx_m: float, cy_m: float, size_m: float, period_s: float) -> NumericCurve:
    """A figure-eight (lemniscate of Gerono) of half-width ``size_m`` traced once per ``period_s``."""
    omega = 2.0 * math.pi / period_s
    return NumericCurve(lambda u: cx_m + size_m * math.sin(omega * u),
                        lambda u: cy_m + size_m * math.sin(omega * u) * math.cos(omega * u))


_EXPRESSION_NAMES: dict[str, Any] = {
    name: getattr(math, name)
    for name in ("sin", "cos", "tan", "asin", "acos", "atan", "atan2", "sinh", "cosh", "tanh",
                 "exp", "log", "sqrt", "hypot", "pi", "e", "fabs")
}
_ALLOWED_NODES = (ast.Expression, ast.BinOp, ast.UnaryOp, ast.Call, ast.Name, ast.Load, ast.Constant,
                  ast.Add, ast.Sub, ast.Mult, ast.Div, ast.Pow, ast.Mod, ast.USub, ast.UAdd)

#: Bounds of an expression: its text, its syntax tree, its numbers, its exponents, and the
#: time its check over the whole domain may take. All arithmetic is in floats (an integer
#: literal becomes a float), so nothing can grow beyond a float: ``9**9**9`` overflows at
#: once instead of computing a number with 370 million digits.
EXPRESSION_MAX_CHARS = 1000
EXPRESSION_MAX_NODES = 300
EXPRESSION_MAX_CONSTANT = 1e12
EXPRESSION_MAX_EXPONENT = 64.0
EXPRESSION_CHECK_MAX_S = 2.0
#: Points at which an expression is checked finite over its domain at load.
EXPRESSION_CHECK_POINTS = 2001


class ExpressionError(ValueError):
    """An expression that is refused at load, or that fails when evaluated."""


def _bounded_pow(base: float, exponent: float) -> float:
    if not abs(exponent) <= EXPRESSION_MAX_EXPONENT:
        raise ExpressionError(f"exponent {exponent!r} is beyond +-{EXPRESSION_MAX_EXPONENT:g}")
    return math.pow(base, exponent)


class _FloatArithmetic(ast.NodeTransformer):
    """Integer literals to floats, ``a ** b`` to a bounded float power."""

    def visit_Constant(self, node: ast.Constant) -> ast.AST:
        value = node.value
        assert isinstance(value, int | float)  # compile_expression refused every other constant
        return ast.copy_location(ast.Constant(float(value)), node)

    def visit_BinOp(self, node: ast.BinOp) -> ast.AST:
        self.generic_visit(node)
        if isinstance(node.op, ast.Pow):
            call = ast.Call(func=ast.Name("_pow", ast.Load()), args=[node.left, node.right], keywords=[])
            return ast.copy_location(call, node)
        return node


def compile_expression(text: str, where: str) -> Callable[[float], float]:
    """Compile a math expression in ``u`` (e.g. ``"2*sin(0.5*u)"``) into a function.

    Only real-valued arithmetic (``+ - * / % **``), numbers, ``u`` and the functions of
    :mod:`math` listed in ``_EXPRESSION_NAMES`` are allowed: no strings or bytes, no
    attributes, subscripts, lambdas or other names; the text, the tree, the numbers and
    the exponents are bounded (``EXPRESSION_MAX_*``). Anything else is refused with an
    :class:`ExpressionError` naming ``where``. The function raises an
    :class:`ExpressionError` naming ``where`` and ``u`` if its value is not a finite
    number (an overflow, a math domain error, a division by zero).
    """
    if not isinstance(text, str):
        raise ExpressionError(f"{where}: an expression is text, got {type(text).__name__}")
    if len(text) > EXPRESSION_MAX_CHARS:
        raise ExpressionError(f"{where}: expression of {len(text)} characters; the limit is {EXPRESSION_MAX_CHARS}")
    try:
        tree = ast.parse(text, mode="eval")
    except SyntaxError as exc:
        raise ExpressionError(f"{where}: not a valid expression {text!r}: {exc.msg}") from None
    except (ValueError, MemoryError, RecursionError) as exc:  # NUL bytes, absurd nesting
        raise ExpressionError(f"{where}: not a valid expression: {exc}") from None
    nodes = list(ast.walk(tree))
    if len(nodes) > EXPRESSION_MAX_NODES:
        raise ExpressionError(f"{where}: expression has {len(nodes)} syntax nodes; the limit is "
                              f"{EXPRESSION_MAX_NODES}")
    for node in nodes:
        if not isinstance(node, _ALLOWED_NODES):
            raise ExpressionError(f"{where}: {type(node).__name__} is not allowed in {text!r}")
        if isinstance(node, ast.Constant):
            value = node.value
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ExpressionError(f"{where}: only real numbers are allowed, not {type(value).__name__} "
                                      f"{value!r:.40} in {text!r:.80}")
            if not abs(value) <= EXPRESSION_MAX_CONSTANT:
                raise ExpressionError(f"{where}: number {value!r:.40} is beyond +-{EXPRESSION_MAX_CONSTANT:g}")
        if isinstance(node, ast.Name) and node.id != "u" and node.id not in _EXPRESSION_NAMES:
            raise ExpressionError(f"{where}: unknown name {node.id!r} in {text!r} (use u and math functions)")
        if isinstance(node, ast.Call) and (not isinstance(node.func, ast.Name) or node.keywords):
            raise ExpressionError(f"{where}: only plain function calls are allowed in {text!r}")
    tree = ast.fix_missing_locations(_FloatArithmetic().visit(tree))
    code = compile(tree, where, "eval")
    names: dict[str, Any] = {**_EXPRESSION_NAMES, "_pow": _bounded_pow}

    def evaluate(u: float) -> float:
        try:
            value = eval(code, {"__builtins__": {}}, {**names, "u": float(u)})
        except ExpressionError as exc:
            raise ExpressionError(f"{where}: at u = {u:.6g}: {exc}") from None
        except (ArithmeticError, ValueError, TypeError) as exc:  # overflow, math domain, wrong arity
            raise ExpressionError(f"{where}: at u = {u:.6g}: {text!r} fails: {exc}") from None
        if not (isinstance(value, float) and math.isfinite(value)):
            raise ExpressionError(f"{where}: at u = {u:.6g}: {text!r} is {value!r}, not a finite number")
        return value

    try:  # fail now, naming the expression, rather than mid-run (a curve starts at u = 0)
        evaluate(0.0)
    except (ArithmeticError, ValueError, TypeError) as exc:
        raise ValueError(f"{where}: {text!r} cannot be evaluated at u = 0: {exc}") from None
    return evaluate


def check_curve_finite(curve: Curve, u_end: float, where: str) -> None:
    """Check the curve, its derivatives and its heading finite at ``EXPRESSION_CHECK_POINTS``
    points of ``[0, u_end]``, within ``EXPRESSION_CHECK_MAX_S``; raise :class:`ExpressionError`
    naming ``where`` and the first ``u`` where it is not."""
    if not (math.isfinite(u_end) and u_end >= 0.0):
        raise ExpressionError(f"{where}: the curve's domain [0, {u_end!r}] is not finite")
    started = time.perf_counter()
    count = EXPRESSION_CHECK_POINTS
    for index in range(count):
        u = u_end * index / (count - 1)
        values = (*curve.position(u), *curve.derivatives(u))
        if not all(math.isfinite(v) for v in values):
            raise ExpressionError(f"{where}: not finite at u = {u:.6g} (position and derivatives {values})")
        if time.perf_counter() - started > EXPRESSION_CHECK_MAX_S:
            raise ExpressionError(f"{where}: evaluating the curve over u in [0, {u_end:.6g}] took more than "
                                  f"{EXPRESSION_CHECK_MAX_S:g} s at {index} of {count} points: too costly to "
                                  "run at the control rate")


# --- time warp: start and stop ramps on a trajectory ------------------------------------


@dataclass(frozen=True, slots=True)
class TimeWarp:
    """``u(t)`` with ``du/dt = (1 - exp(-t/tau)) (1 - exp(-(T - t)/tau2))``.

    ``tau_s = 0`` disables the start ramp; ``duration_s = None`` or
    ``tau2_s = 0`` disables the stop ramp. Closed form, so the reference is a
    pure function of ``t``.
    """

    tau_s: float
    tau2_s: float
    duration_s: float | None

    def _stop(self) -> bool:
        return self.duration_s is not None and self.tau2_s > 0.0

    def u(self, t_s: float) -> float:
        """``u(t) = ∫0^t du/dt``, in closed form."""
        t = t_s
        tau, tau2 = self.tau_s, self.tau2_s
        start_term = tau * (1.0 - math.exp(-t / tau)) if tau > 0.0 else 0.0
        if not self._stop():
            return t - start_term
        assert self.duration_s is not None
        T = self.duration_s
        stop_term = tau2 * (math.exp(-(T - t) / tau2) - math.exp(-T / tau2))
        if tau <= 0.0:
            return t - stop_term
        k = 1.0 / tau2 - 1.0 / tau
        # (exp(k t) - 1) / k, through expm1: exact for a tiny k too (tau and tau2 nearly equal)
        cross = math.exp(-T / tau2) * (math.expm1(k * t) / k if k != 0.0 else t)
        return t - start_term - stop_term + cross

    def rates(self, t_s: float) -> tuple[float, float]:
        """``(du/dt, d2u/dt2)``."""
        tau, tau2 = self.tau_s, self.tau2_s
        a = 1.0 - math.exp(-t_s / tau) if tau > 0.0 else 1.0
        a_dot = math.exp(-t_s / tau) / tau if tau > 0.0 else 0.0
        if not self._stop():
            return a, a_dot
        assert self.duration_s is not None
        remaining = self.duration_s - t_s
        b = 1.0 - math.exp(-remaining / tau2)
        b_dot = -math.exp(-remaining / tau2) / tau2
        return a * b, a_dot * b + a * b_dot


class Trajectory:
    """A curve followed in time: the reference of sections IV-A and IV-B."""

    kind = "trajectory"

    def __init__(self, curve: Curve, warp: TimeWarp) -> None:
        self.curve = curve
        self.warp = warp

    def _state_at(self, t_s: float, finished: bool) -> DesiredState:
        u = self.warp.u(t_s)
        u_dot, u_ddot = (0.0, 0.0) if finished else self.warp.rates(t_s)
        x, y = self.curve.position(u)
        dx, dy, ddx, ddy = self.curve.derivatives(u)
        # Chain rule: d/dt x(u(t)) = x' u_dot;  d2/dt2 = x'' u_dot^2 + x' u_ddot.
        xd_dot, yd_dot = dx * u_dot, dy * u_dot
        xd_ddot, yd_ddot = ddx * u_dot * u_dot + dx * u_ddot, ddy * u_dot * u_dot + dy * u_ddot
        theta_d = math.atan2(dy, dx)
        v_d = desired_forward_velocity(xd_dot, yd_dot)
        w_d = desired_angular_velocity(xd_dot, yd_dot, xd_ddot, yd_ddot)
        require_finite("trajectory sample", "x_d y_d theta_d v_d w_d", x, y, theta_d, v_d, w_d)
        return DesiredState(Pose2D(x, y, theta_d), v_d, w_d, finished)

    def sample(self, t_s: float, robot: Pose2D) -> DesiredState:
        """At ``t = duration`` the state is the limit from before (finished);
        after it the desired point holds still."""
        duration = self.warp.duration_s
        if duration is not None and t_s >= duration:
            state = self._state_at(duration, finished=t_s > duration)
            return DesiredState(state.pose, state.v_d, state.w_d, True)
        return self._state_at(max(t_s, 0.0), finished=False)

    @property
    def goal(self) -> Pose2D:
        if self.warp.duration_s is None:
            return self._state_at(0.0, finished=False).pose  # endless: no goal but the start
        return self._state_at(self.warp.duration_s, finished=True).pose


# --- discrete paths: waypoint polylines --------------------------------------------------


class WaypointPath:
    """The discrete path of section V.

    ``s`` of the stop ramp is the robot's distance to the stop measured along
    the path: the path length left after the robot's closest point on it. The
    paper's straight-line distance to the stop grows again when the rover
    overshoots the stop (and so does ``v_r``, which then drives it on past the
    goal), and shrinks wherever a path passes close to its own end; measured
    along the path it does neither. The closest point is searched only from the
    robot's last one up to the desired point's segment, so a path that
    crosses itself is followed in order.
    """

    kind = "waypoints"
    #: The desired point snaps to the end once it, or the robot, is this close
    #: to it along the path: both approach it exponentially, so "exactly there"
    #: would take unbounded time. A step of at most this in the desired point is
    #: smoothed by the neurons like any other.
    END_SNAP_M = 0.01

    #: The most points a path may have: more is refused with this number named.
    MAX_POINTS = 1_000_000

    def __init__(self, points: Sequence[tuple[float, float]], v0_mps: float, tau_s: float, tau2_m: float) -> None:
        """Linear in the number of points (one pass each for checks, segments and arc lengths)."""
        if len(points) < 2:
            raise ValueError(f"a waypoint path needs at least 2 points, got {len(points)}")
        if len(points) > self.MAX_POINTS:
            raise ValueError(f"a waypoint path has at most {self.MAX_POINTS} points, got {len(points)}")
        for index, (x, y) in enumerate(points):
            require_finite(f"waypoint {index}", "x_m y_m", x, y)
        segments = [(a, b) for a, b in itertools.pairwise(points) if math.dist(a, b) > 0.0]
        if not segments:
            raise ValueError(f"a waypoint path needs two distinct points; all {len(points)} are at {points[0]}")
        if not (math.isfinite(v0_mps) and v0_mps > 0.0):
            raise ValueError(f"waypoint path: v0_mps must be > 0, got {v0_mps}")
        self.points = [(float(x), float(y)) for x, y in points]
        self.v0_mps = v0_mps
        self.tau_s = tau_s
        self.tau2_m = tau2_m
        self._segments = segments
        self._lengths = [math.dist(a, b) for a, b in segments]
        self._starts_m = list(itertools.accumulate(self._lengths[:-1], initial=0.0))
        self._headings = [math.atan2(b[1] - a[1], b[0] - a[0]) for a, b in segments]
        #: Per segment: start point, unit direction, length, arc length at its start.
        self._geometry = [(a[0], a[1], (b[0] - a[0]) / length, (b[1] - a[1]) / length, length, start)
                          for (a, b), length, start in zip(segments, self._lengths, self._starts_m, strict=True)]
        self.length_m = math.fsum(self._lengths)
        self.reset()

    def reset(self) -> None:
        #: Arc length of the desired point, and of the robot's closest point.
        self.s_d_m = 0.0
        self.s_robot_m = 0.0
        self._robot_segment = 0
        self._v_r = 0.0
        self._last_t_s: float | None = None

    def _segment_of(self, s_m: float) -> int:
        return max(bisect.bisect_right(self._starts_m, s_m) - 1, 0)

    def pose_at(self, s_m: float) -> Pose2D:
        """The point at arc length ``s_m`` with the heading of its segment."""
        s_m = min(max(s_m, 0.0), self.length_m)
        index = self._segment_of(s_m)
        ax, ay, ux, uy, length, start = self._geometry[index]
        along = min(s_m - start, length)
        return Pose2D(ax + along * ux, ay + along * uy, self._headings[index])

    @property
    def goal(self) -> Pose2D:
        return self.pose_at(self.length_m)

    def _project_robot(self, robot: Pose2D) -> None:
        """Move the robot's closest point on, from its last segment to the desired point's."""
        best_distance_sq, best_s, best_index = math.inf, self.s_robot_m, self._robot_segment
        last = max(self._segment_of(self.s_d_m), self._robot_segment)
        x, y = robot.x_m, robot.y_m
        for index in range(self._robot_segment, last + 1):
            ax, ay, ux, uy, length, start = self._geometry[index]
            along = (x - ax) * ux + (y - ay) * uy
            along = 0.0 if along < 0.0 else length if along > length else along
            dx, dy = x - ax - along * ux, y - ay - along * uy
            distance_sq = dx * dx + dy * dy
            if distance_sq < best_distance_sq:
                best_distance_sq, best_s, best_index = distance_sq, start + along, index
        self.s_robot_m, self._robot_segment = best_s, best_index

    def ramped_speed(self, t_s: float) -> float:
        """``v_r = v0 (1 - exp(-t/tau)) (1 - exp(-s/tau2))``, ``s`` the robot's distance
        to the stop along the path."""
        return self.v0_mps * start_ramp(t_s, self.tau_s) * stop_ramp(self.length_m - self.s_robot_m, self.tau2_m)

    def remaining_from(self, robot: Pose2D) -> WaypointPath:
        """The rest of this path from where the rover is: from its position, through
        its closest point on the path, to the end; with the same speed and ramps."""
        self._project_robot(robot)
        closest = self.pose_at(self.s_robot_m)
        points = [(robot.x_m, robot.y_m), (closest.x_m, closest.y_m)]
        points += [end for _, end in self._segments[self._robot_segment:]]
        distinct = [p for i, p in enumerate(points) if i == 0 or math.dist(p, points[i - 1]) > 1e-3]
        if len(distinct) < 2:
            # The rover is at the end: nothing is left. The last END_SNAP_M of the last
            # segment ends where this path ends, with its heading, and its first sample
            # is finished (the rover is within the snap distance of its end).
            (end_x, end_y), (ux, uy) = self._segments[-1][1], self._geometry[-1][2:4]
            distinct = [(end_x - self.END_SNAP_M * ux, end_y - self.END_SNAP_M * uy), (end_x, end_y)]
        return WaypointPath(distinct, self.v0_mps, self.tau_s, self.tau2_m)

    def sample(self, t_s: float, robot: Pose2D) -> DesiredState:
        """(A NaN robot pose moves nothing here: its distances compare false. The
        tracker refuses it before this is called.)"""
        dt_s = 0.0 if self._last_t_s is None else max(t_s - self._last_t_s, 0.0)
        self._last_t_s = t_s
        # The desired point moves on at the speed it had (explicit step); then
        # v_r is taken for the robot where it now is.
        self.s_d_m = min(self.length_m, self.s_d_m + self._v_r * dt_s)
        self._project_robot(robot)
        if min(self.length_m - self.s_d_m, self.length_m - self.s_robot_m) < self.END_SNAP_M:
            self.s_d_m = self.length_m
        self._v_r = self.ramped_speed(t_s)
        finished = self.s_d_m >= self.length_m
        return DesiredState(self.pose_at(self.s_d_m), self._v_r, 0.0, finished, self.length_m - self.s_d_m)


class PlannedWaypointPath(WaypointPath):
    """A waypoint path whose desired posture respects the rover (an extension of section V,
    see :mod:`service.tracking.speed_profile`): corners become arcs within
    ``corner_tolerance_m``, ``v_r`` is planned from the rover's limits and lag, ``w_d = v_r kappa``.

    The desired point's progress follows the rover's: it never falls behind the rover's closest
    point on the smoothed path, its lead over it is at most ``max_lead_m``, and beyond
    ``free_lead_m`` it slows (:func:`service.tracking.speed_profile.lead_factor`), so a rover that
    lags (a slow actuator, a slope, a wheel slipping) is waited for rather than left behind.
    The posture fed to (3) and the ``v_r, w_d`` fed to (27)-(28) are the only change.
    """

    kind = "waypoints"

    def __init__(self, points: Sequence[tuple[float, float]], v0_mps: float, tau_s: float,
                 limits: ProfileLimits, free_lead_m: float | None = None, max_lead_m: float | None = None) -> None:
        super().__init__(points, v0_mps, tau_s, tau2_m=0.0)
        self.limits = limits
        self.polyline = Polyline(self.points)
        self.pieces = smoothed_pieces(self.polyline, limits)
        if not self.pieces:  # every straight left out as too short, and no corner
            raise ValueError(f"a planned waypoint path needs a leg longer than 1e-06 m or a corner; got "
                             f"{len(self.points)} points over {self.length_m:.3g} m")
        self.smooth_length_m = self.pieces[-1].s_end_m
        self.caps_mps = [piece_speed_cap_mps(p, limits) for p in self.pieces]
        # planned_speed looks only at the pieces that can lower the speed at s: those within the
        # largest influence of any (a millimetre more, far above rounding), found by bisection.
        self._piece_starts_m = [p.s_start_m for p in self.pieces]
        self._piece_ends_m = [p.s_end_m for p in self.pieces]
        self._reach_m = max(influence_m(cap, limits) for cap in self.caps_mps) + 1e-3
        # A rover that lags by T trails its desired point by about v0 T at cruise: that much is free.
        lag_lead_m = 0.2 + limits.max_speed_mps * limits.actuator_lag_s
        self.free_lead_m = free_lead_m if free_lead_m is not None else lag_lead_m
        self.max_lead_m = max_lead_m if max_lead_m is not None else self.free_lead_m + 0.4
        #: How far ahead in time of the desired point ``kappa`` is taken for ``w_d``: the actuator's
        #: lag, unless the pose given is already predicted over it (:meth:`use_predicted_pose`).
        self.kappa_ahead_s = limits.actuator_lag_s
        self.reset()

    def use_predicted_pose(self) -> None:
        """The pose this reference is given is predicted over the actuator's lag
        (:mod:`service.tracking.predictor`): ``w_d`` then takes ``kappa`` at the desired point
        itself, or the turn would be led by the lag twice."""
        self.kappa_ahead_s = 0.0

    def reset(self) -> None:
        super().reset()
        self._piece = 0
        self._robot_piece = 0
        self._kappa = 0.0

    def _piece_of(self, s_m: float, hint: int) -> int:
        index = min(max(hint, 0), len(self.pieces) - 1)
        while index + 1 < len(self.pieces) and self.pieces[index].s_end_m <= s_m:
            index += 1
        while index > 0 and self.pieces[index].s_start_m > s_m:
            index -= 1
        return index

    def smooth_pose_at(self, s_m: float) -> tuple[Pose2D, float]:
        """The posture on the smoothed path at arc length ``s_m``, and its curvature there."""
        s_m = min(max(s_m, 0.0), self.smooth_length_m)
        self._piece = self._piece_of(s_m, self._piece)
        piece = self.pieces[self._piece]
        x, y, theta = piece.pose_at(s_m - piece.s_start_m)
        kappa = piece.kappa_at(s_m - piece.s_start_m) if isinstance(piece, CornerPiece) else piece.kappa_radpm
        return Pose2D(x, y, theta), kappa

    def _project_robot_smooth(self, robot: Pose2D) -> None:
        """The robot's closest point on the smoothed path, searched from its last piece on to
        the one the desired point is in (a path that crosses itself is followed in order)."""
        last = self._piece_of(self.s_d_m, self._piece)
        best_sq, best_s, best_index = math.inf, self.s_robot_m, self._robot_piece
        for index in range(self._robot_piece, max(last, self._robot_piece) + 1):
            piece = self.pieces[index]
            along = piece.closest_along_m(robot.x_m, robot.y_m)
            x, y, _ = piece.pose_at(along)
            distance_sq = (robot.x_m - x) ** 2 + (robot.y_m - y) ** 2
            if distance_sq < best_sq:
                best_sq, best_s, best_index = distance_sq, piece.s_start_m + along, index
        self.s_robot_m, self._robot_piece = max(best_s, self.s_robot_m), best_index

    def planned_speed(self, s_m: float) -> float:
        """:func:`planned_speed_mps` at ``s_m``: over the pieces within reach of it, whose minimum is
        that over all of them (the others' curves are above the top speed, the own piece's cap not)."""
        lo = bisect.bisect_left(self._piece_ends_m, s_m - self._reach_m)
        hi = bisect.bisect_right(self._piece_starts_m, s_m + self._reach_m)
        return planned_speed_mps(s_m, self.pieces[lo:hi], self.caps_mps[lo:hi], self.smooth_length_m, self.limits)

    def remaining_from(self, robot: Pose2D) -> WaypointPath:
        rest = super().remaining_from(robot)
        return PlannedWaypointPath(rest.points, self.v0_mps, self.tau_s, self.limits, self.free_lead_m, self.max_lead_m)

    def sample(self, t_s: float, robot: Pose2D) -> DesiredState:
        dt_s = 0.0 if self._last_t_s is None else max(t_s - self._last_t_s, 0.0)
        self._last_t_s = t_s
        length = self.smooth_length_m
        # The desired point moves on at the speed it had (explicit step), never behind the rover's
        # closest point and never more than max_lead_m ahead of it.
        self.s_d_m = min(length, self.s_d_m + self._v_r * dt_s)
        self._project_robot_smooth(robot)
        self.s_d_m = min(max(self.s_d_m, self.s_robot_m), self.s_robot_m + self.max_lead_m, length)
        if min(length - self.s_d_m, length - self.s_robot_m) < self.END_SNAP_M:
            self.s_d_m = length
        lead = self.s_d_m - self.s_robot_m
        # Speed and curvature are smoothed by a first-order lag and taken as far ahead as the lag
        # delays them (the desired point's travel over smoothing_s).
        smoothing_s = self.limits.speed_smoothing_s
        ahead_m = min(self.s_d_m + self._v_r * smoothing_s, length)
        # (Ahead for a slowing, not for a speeding up: the rover leaves a corner's curve first.)
        target = (min(self.planned_speed(ahead_m), self.planned_speed(self.s_d_m)) * start_ramp(t_s, self.tau_s)
                  * lead_factor(lead, self.free_lead_m, self.max_lead_m))
        self._v_r = smoothed_speed_mps(self._v_r, target, dt_s, smoothing_s)
        # w_d = v_r kappa, kappa taken the actuator's lag ahead (unless the pose is predicted over it):
        # the rover turns when the posture does.
        _, self._kappa = self.smooth_pose_at(min(self.s_d_m + self._v_r * self.kappa_ahead_s, length))
        pose, _ = self.smooth_pose_at(self.s_d_m)
        finished = self.s_d_m >= length
        return DesiredState(pose, self._v_r, self._v_r * self._kappa, finished, length - self.s_d_m)


def reference_path(reference: Reference, spacing_m: float = 0.05) -> Polyline | None:
    """The path a reference runs along, as a polyline: a waypoint path's own vertices; a
    trajectory's curve sampled every ``spacing_m`` or so up to its end. None for an endless
    trajectory (it has no path to measure against)."""
    if isinstance(reference, WaypointPath):
        return Polyline(reference.points)
    if isinstance(reference, Trajectory) and reference.warp.duration_s is not None:
        u_end = reference.warp.u(reference.warp.duration_s)
        # The curve's speed per unit u bounds the spacing: sample finely, then drop near-duplicates.
        n = 2000
        points = [reference.curve.position(u_end * i / n) for i in range(n + 1)]
        kept = [points[0]]
        for point in points[1:-1]:
            if math.dist(point, kept[-1]) >= spacing_m:
                kept.append(point)
        kept.append(points[-1])
        try:
            return Polyline(kept)
        except ValueError:
            return None
    return None
