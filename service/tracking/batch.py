"""The tracker's math for N candidates at once: numpy arrays, one element per candidate.

The same equations as the scalar tracker (:mod:`service.tracking.control`, ``limits``,
``kinematics``, ``paths``), written over arrays and in the same order of operations, so that
one candidate reproduces the scalar tracker to rounding. Each candidate has its own gains and
its own rover limits; the reference's geometry and profile are shared by the batch (its
state, where it has one, is per candidate). Pure: no I/O, no globals.

The lock-step runner that drives this against a batched plant is :mod:`sim.batch`.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, Protocol, TypeVar

import numpy as np
import numpy.typing as npt

from service.tracking.geometry import VERTEX_M, Polyline
from service.tracking.paths import PlannedWaypointPath, Reference, Trajectory, WaypointPath
from service.tracking.predictor import PredictorParams, lagged_twist, predict_pose
from service.tracking.speed_profile import CornerPiece

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

ControllerKind = Literal["discrete", "neurodynamic", "backstepping"]
_TWO_PI = 2.0 * math.pi
#: Samples per block in the search for the closest point of a corner's curve.
_BLOCK = 16
#: The longest interval of arc length over which the planned speed's pieces are sorted out.
_SPEED_INTERVAL_M = 0.1
_EMPTY: Array = np.empty(0)
#: Up to this many segments in a window, a run of at least :data:`_DIRECT_MIN_ROWS` rows on one
#: path is measured against each segment in turn, its figures scalars (no gathers): cheaper than
#: the anchored search's gathers, once the rows are enough to outweigh a dozen numpy calls per
#: segment (measured: at 150 rows a run it is twice the anchored search's time; at 1500 even).
_DIRECT_SEGMENTS = 8
_DIRECT_MIN_ROWS = 1500


def wrap_angle_rad(angle_rad: Array) -> Array:
    """:func:`service.tracking.types.wrap_angle_rad` over an array: into [-pi, pi). (The modulo,
    slow, only where it changes anything: ``x % 2 pi`` is ``x`` for ``0 <= x < 2 pi``.)"""
    shifted = angle_rad + math.pi
    outside = ~((shifted >= 0.0) & (shifted < _TWO_PI))
    if outside.any():
        shifted[outside] = np.mod(shifted[outside], _TWO_PI)
    return np.asarray(shifted - math.pi, dtype=np.float64)


# --- (3), (11), (12)-(16), (27)-(30) ------------------------------------------------------------


def local_error(x_c: Array, y_c: Array, theta_c: Array, x_d: Array, y_d: Array,
                theta_d: Array) -> tuple[Array, Array, Array]:
    """Equation (3) for every candidate: ``(e_D, e_L, e_theta)``."""
    e_x = x_d - x_c
    e_y = y_d - y_c
    cos_c = np.cos(theta_c)
    sin_c = np.sin(theta_c)
    return cos_c * e_x + sin_c * e_y, -sin_c * e_x + cos_c * e_y, wrap_angle_rad(theta_d - theta_c)


def shunting_step(x: Array, u: Array, A: Array, B: Array, D: Array, dt_s: float) -> Array:
    """The exact zero-order-hold step of the shunting neuron (11)
    (:func:`service.tracking.control.shunting_step`), per candidate."""
    excitation = np.maximum(u, 0.0)  # f(u)
    inhibition = np.maximum(-u, 0.0)  # g(u)
    rate = A + excitation + inhibition
    x_inf = (B * excitation - D * inhibition) / rate
    return x_inf + (x - x_inf) * np.exp(-rate * dt_s)


@dataclass(frozen=True)
class BatchGains:
    """One gain set per candidate. ``discrete`` (27)-(30) and ``neurodynamic`` (14)-(16) use
    ``k2, k3, A, B, D``; ``backstepping`` (12)-(13) uses ``c1, c2, c3``."""

    kind: ControllerKind
    k2: Array
    k3: Array
    A: Array
    B: Array
    D: Array
    c1: Array
    c2: Array
    c3: Array

    @staticmethod
    def neuro(kind: Literal["discrete", "neurodynamic"], k2: Array, k3: Array, A: Array, B: Array,
              D: Array) -> BatchGains:
        arrays = [np.asarray(a, dtype=np.float64) for a in (k2, k3, A, B, D)]
        n = max(a.size for a in arrays)
        k2_, k3_, A_, B_, D_ = (np.broadcast_to(a, (n,)).copy() for a in arrays)
        for name, a in (("k2", k2_), ("k3", k3_), ("A", A_), ("B", B_), ("D", D_)):
            if not (np.all(np.isfinite(a)) and np.all(a > 0.0)):
                raise ValueError(f"BatchGains.{name} must be finite and > 0")
        zero = np.zeros(n)
        return BatchGains(kind, k2_, k3_, A_, B_, D_, zero, zero, zero)

    @staticmethod
    def backstepping(c1: Array, c2: Array, c3: Array) -> BatchGains:
        arrays = [np.asarray(a, dtype=np.float64) for a in (c1, c2, c3)]
        n = max(a.size for a in arrays)
        c1_, c2_, c3_ = (np.broadcast_to(a, (n,)).copy() for a in arrays)
        one = np.ones(n)
        return BatchGains("backstepping", one, one, one, one, one, c1_, c2_, c3_)

    @property
    def n(self) -> int:
        return int(self.k2.size)

    def take(self, rows: IntArray) -> BatchGains:
        return BatchGains(self.kind, self.k2[rows], self.k3[rows], self.A[rows], self.B[rows], self.D[rows],
                          self.c1[rows], self.c2[rows], self.c3[rows])


class BatchController:
    """The controllers of :mod:`service.tracking.control` for N candidates, neurons at rest."""

    def __init__(self, gains: BatchGains) -> None:
        self.gains = gains
        n = gains.n
        self.v_s = np.zeros(n)
        self.beta = np.zeros(n)
        self._e_D_held = np.zeros(n)
        self._e_theta_held = np.zeros(n)

    def take(self, rows: IntArray) -> None:
        """Keep only these candidates' rows."""
        self.gains = self.gains.take(rows)
        self.v_s, self.beta = self.v_s[rows], self.beta[rows]
        self._e_D_held, self._e_theta_held = self._e_D_held[rows], self._e_theta_held[rows]

    def step(self, e_D: Array, e_L: Array, e_theta: Array, v_d: Array, w_d: Array,
             dt_s: float) -> tuple[Array, Array]:
        """``(v_c, w_c)``; the neurons advance over ``dt_s`` with the previous step's input held."""
        k = self.gains
        if k.kind == "backstepping":  # (12)-(13)
            v_c = k.c1 * e_D + v_d * np.cos(e_theta)
            w_c = w_d + k.c2 * v_d * e_L + k.c3 * v_d * np.sin(e_theta)
            return v_c, w_c
        self.v_s = shunting_step(self.v_s, self._e_D_held, k.A, k.B, k.D, dt_s)
        self._e_D_held = e_D
        if k.kind == "neurodynamic":  # (14)-(16)
            v_c = self.v_s + v_d * np.cos(e_theta)
            w_c = w_d + k.k2 * v_d * e_L + k.k3 * v_d * np.sin(e_theta)
            return v_c, w_c
        self.beta = shunting_step(self.beta, self._e_theta_held, k.A, k.B, k.D, dt_s)  # (30)
        self._e_theta_held = e_theta
        v_c = self.v_s + v_d * np.cos(self.beta)  # (27)
        w_c = w_d + k.k2 * v_d * e_L + k.k3 * v_d * np.sin(self.beta)  # (28)
        return v_c, w_c


# --- the rover's limits (service.tracking.limits) --------------------------------------------------


@dataclass(frozen=True)
class BatchLimits:
    """:class:`service.tracking.limits.RoverLimits` per candidate (inf for none)."""

    max_speed_mps: Array
    max_turn_rate_radps: Array
    max_wheel_speed_radps: Array
    max_accel_mps2: Array
    max_ang_accel_radps2: Array
    wheel_radius_m: float
    track_width_m: float
    min_turn_radius_m: float = 0.0

    def take(self, rows: IntArray) -> BatchLimits:
        return BatchLimits(self.max_speed_mps[rows], self.max_turn_rate_radps[rows],
                           self.max_wheel_speed_radps[rows], self.max_accel_mps2[rows],
                           self.max_ang_accel_radps2[rows], self.wheel_radius_m, self.track_width_m,
                           self.min_turn_radius_m)


def apply_limits(v_c: Array, w_c: Array, v_prev: Array, w_prev: Array, dt_s: float,
                 limits: BatchLimits) -> tuple[Array, Array]:
    """:func:`service.tracking.limits.apply_limits` per candidate: saturate the speeds by one factor
    (the curvature kept), then move from the previous command no faster than the accelerations."""
    if limits.min_turn_radius_m > 0.0:  # the curvature's own limit first, as the scalar one
        radius = limits.min_turn_radius_m
        w_c = np.where(np.abs(w_c) * radius > np.abs(v_c), np.copysign(np.abs(v_c) / radius, w_c), w_c)
    # Each "if |x| > limit: scale = min(scale, limit / |x|)" of the scalar is scale = fmin(scale,
    # limit / |x|): where |x| <= limit the quotient is >= 1 (division rounds monotonically), and
    # where it is 0 / 0, inf / inf or NaN (the scalar's comparison false), fmin keeps the other.
    with np.errstate(divide="ignore", invalid="ignore"):
        abs_v, abs_w = np.abs(v_c), np.abs(w_c)
        scale = np.fmin(1.0, limits.max_speed_mps / abs_v)
        np.fmin(scale, limits.max_turn_rate_radps / abs_w, out=scale)
        fastest_wheel_radps = (abs_v + 0.5 * limits.track_width_m * abs_w) / limits.wheel_radius_m
        np.fmin(scale, limits.max_wheel_speed_radps / fastest_wheel_radps, out=scale)
        v_sat, w_sat = v_c * scale, w_c * scale
        dv, dw = v_sat - v_prev, w_sat - w_prev
        fraction = np.fmin(1.0, limits.max_accel_mps2 * dt_s / np.abs(dv))
        np.fmin(fraction, limits.max_ang_accel_radps2 * dt_s / np.abs(dw), out=fraction)
    limited = fraction < 1.0
    return (np.where(limited, v_prev + fraction * dv, v_sat), np.where(limited, w_prev + fraction * dw, w_sat))


def wheel_speeds_from_twist(v_mps: Array, w_radps: Array, R_m: float, D_w_m: float) -> tuple[Array, Array]:
    """(25)-(26) in NED, as :func:`service.tracking.kinematics.wheel_speeds_from_twist`."""
    half_track_w = 0.5 * D_w_m * w_radps
    return (v_mps + half_track_w) / R_m, (v_mps - half_track_w) / R_m


def twist_from_wheel_speeds(left_radps: Array, right_radps: Array, R_m: float, D_w_m: float) -> tuple[Array, Array]:
    """The inverse of (25)-(26)."""
    return 0.5 * R_m * (left_radps + right_radps), R_m * (left_radps - right_radps) / D_w_m


def integrate_arc(x_m: Array, y_m: Array, theta_rad: Array, v_mps: Array, w_radps: Array,
                  dt_s: float) -> tuple[Array, Array, Array]:
    """The unicycle (2) moved exactly along its arc, as :func:`service.tracking.kinematics.integrate_arc`."""
    dtheta_rad = w_radps * dt_s
    half = 0.5 * dtheta_rad
    distance_m = v_mps * dt_s * _sinc(half)
    mean_heading_rad = theta_rad + half
    return (x_m + distance_m * np.cos(mean_heading_rad), y_m + distance_m * np.sin(mean_heading_rad),
            wrap_angle_rad(theta_rad + dtheta_rad))


#: Up to this half heading change, ``sin(h) / h`` is its Taylor series to ``h^8`` (the next term,
#: ``h^10 / 11!``, is below 3e-18 there: under half a rounding of 1).
_SINC_SERIES_RAD = 0.1


def _sinc(half_rad: Array) -> Array:
    """``sin(h) / h`` (1 at 0), as the scalar ``integrate_arc``'s chord factor to rounding: by its
    series where ``|h| <= 0.1`` (a step's heading change, nearly always: five passes, no sine), by
    ``np.sin`` elsewhere."""
    h_sq = half_rad * half_rad
    sinc = 1.0 - h_sq / 6.0 * (1.0 - h_sq / 20.0 * (1.0 - h_sq / 42.0 * (1.0 - h_sq / 72.0)))
    wide = np.flatnonzero(~(np.abs(half_rad) <= _SINC_SERIES_RAD))
    if wide.size:
        with np.errstate(invalid="ignore", divide="ignore"):
            sinc[wide] = np.sin(half_rad[wide]) / half_rad[wide]
    return np.asarray(sinc, dtype=np.float64)


# --- references ----------------------------------------------------------------------------------


@dataclass
class BatchDesired:
    x_m: Array
    y_m: Array
    theta_rad: Array
    v_d: Array
    w_d: Array
    finished: BoolArray


class BatchReference(Protocol):
    #: The goal: one for every candidate, or one each.
    goal_x_m: float | Array
    goal_y_m: float | Array

    def sample(self, k: int, t_s: float, dt_s: float, x_m: Array, y_m: Array) -> BatchDesired:
        """The desired state of step ``k`` (time ``t_s``, ``dt_s`` since the last) for every candidate."""
        ...

    def take(self, rows: IntArray) -> None:
        """Keep only these candidates' rows."""
        ...


class BatchTrajectory:
    """A trajectory is a function of time alone: tabulated once, by the scalar reference itself,
    for the steps ``t_k = k dt``, and shared by every candidate."""

    def __init__(self, reference: Trajectory, n: int, dt_s: float, n_steps: int) -> None:
        rows = []
        from service.tracking.types import Pose2D
        still = Pose2D(0.0, 0.0, 0.0)
        for k in range(n_steps + 1):
            s = reference.sample(k * dt_s, still)
            rows.append((s.pose.x_m, s.pose.y_m, s.pose.theta_rad, s.v_d, s.w_d, float(s.finished)))
        self._table = np.array(rows)
        self._n = n
        goal = reference.goal
        self.goal_x_m: float | Array = goal.x_m
        self.goal_y_m: float | Array = goal.y_m

    def take(self, rows: IntArray) -> None:
        self._n = int(rows.size)

    def sample(self, k: int, t_s: float, dt_s: float, x_m: Array, y_m: Array) -> BatchDesired:
        x, y, th, v, w, fin = self._table[k]
        n = self._n
        return BatchDesired(np.full(n, x), np.full(n, y), np.full(n, th), np.full(n, v), np.full(n, w),
                            np.full(n, fin > 0.5))


def _start_ramp(t_s: float, tau_s: float) -> float:
    if tau_s <= 0.0:
        return 1.0
    return 1.0 - math.exp(-max(t_s, 0.0) / tau_s)


class BatchWaypointPath:
    """The discrete path of section V (:class:`service.tracking.paths.WaypointPath`), its desired
    point and the robot's closest point on it per candidate."""

    def __init__(self, reference: WaypointPath, n: int) -> None:
        geometry = reference._geometry
        self._ax = np.array([g[0] for g in geometry])
        self._ay = np.array([g[1] for g in geometry])
        self._ux = np.array([g[2] for g in geometry])
        self._uy = np.array([g[3] for g in geometry])
        self._len = np.array([g[4] for g in geometry])
        self._start = np.array([g[5] for g in geometry])
        self._heading = np.array(reference._headings)
        self.length_m = reference.length_m
        self.v0_mps, self.tau_s, self.tau2_m = reference.v0_mps, reference.tau_s, reference.tau2_m
        self.end_snap_m = reference.END_SNAP_M
        goal = reference.goal
        self.goal_x_m: float | Array = goal.x_m
        self.goal_y_m: float | Array = goal.y_m
        self.s_d_m = np.zeros(n)
        self.s_robot_m = np.zeros(n)
        self._robot_segment = np.zeros(n, dtype=np.int64)
        self._d_segment = np.zeros(n, dtype=np.int64)  # the desired point's, walked on from step to step
        self._v_r = np.zeros(n)

    def take(self, rows: IntArray) -> None:
        self.s_d_m, self.s_robot_m = self.s_d_m[rows], self.s_robot_m[rows]
        self._robot_segment, self._v_r = self._robot_segment[rows], self._v_r[rows]
        self._d_segment = self._d_segment[rows]

    def _segment_of(self, s_m: Array, hint: IntArray | None = None) -> IntArray:
        if hint is not None:
            return _settle(self._start, s_m, hint, 0, self._len.size - 1)
        return np.maximum(np.searchsorted(self._start, s_m, side="right") - 1, 0)

    def _project_robot(self, x: Array, y: Array) -> None:
        """Each robot's closest point, from its last segment on to its desired point's, in order
        (the first closest wins): a few segments per candidate wherever each one is."""
        first = self._robot_segment
        self._d_segment = self._segment_of(self.s_d_m, self._d_segment)
        last = np.maximum(self._d_segment, first)
        best_sq = np.full(x.shape, np.inf)
        best_s, best_index = self.s_robot_m.copy(), first.copy()
        lo, hi = int(first.min()), int(last.max())
        if hi - lo + 1 <= _DIRECT_SEGMENTS and x.size >= _DIRECT_MIN_ROWS:  # one at a time, no gathers
            _closest_on_segments(x, y, lo, hi, first, last,
                                 (self._ax, self._ay, self._ux, self._uy, self._len, self._start), best_sq, best_s,
                                 best_index)
            self.s_robot_m, self._robot_segment = best_s, best_index
            return
        top = self._len.size - 1
        for step in range(int((last - first).max()) + 1):
            index = np.minimum(first + step, top)
            ax, ay, ux, uy = self._ax[index], self._ay[index], self._ux[index], self._uy[index]
            along = np.clip((x - ax) * ux + (y - ay) * uy, 0.0, self._len[index])
            dx, dy = x - ax - along * ux, y - ay - along * uy
            distance_sq = dx * dx + dy * dy
            better = (distance_sq < best_sq) & (first + step <= last)
            best_sq = np.where(better, distance_sq, best_sq)
            best_s = np.where(better, self._start[index] + along, best_s)
            best_index = np.where(better, index, best_index)
        self.s_robot_m, self._robot_segment = best_s, best_index

    def pose_at(self, s_m: Array, hint: IntArray | None = None) -> tuple[Array, Array, Array]:
        s_m = np.minimum(np.maximum(s_m, 0.0), self.length_m)
        index = self._segment_of(s_m, hint)
        along = np.minimum(s_m - self._start[index], self._len[index])
        return (self._ax[index] + along * self._ux[index], self._ay[index] + along * self._uy[index],
                self._heading[index])

    def sample(self, k: int, t_s: float, dt_s: float, x_m: Array, y_m: Array) -> BatchDesired:
        length = self.length_m
        self.s_d_m = np.minimum(length, self.s_d_m + self._v_r * dt_s)
        self._project_robot(x_m, y_m)
        snap = np.minimum(length - self.s_d_m, length - self.s_robot_m) < self.end_snap_m
        self.s_d_m = np.where(snap, length, self.s_d_m)
        stop = (1.0 - np.exp(-np.maximum(length - self.s_robot_m, 0.0) / self.tau2_m) if self.tau2_m > 0.0
                else np.ones_like(x_m))
        self._v_r = self.v0_mps * _start_ramp(t_s, self.tau_s) * stop
        x, y, th = self.pose_at(self.s_d_m, self._d_segment)
        return BatchDesired(x, y, th, self._v_r, np.zeros_like(x_m), self.s_d_m >= length)


class BatchPlannedPath:
    """The planned waypoint path (:class:`service.tracking.paths.PlannedWaypointPath`, the speed
    profile of :mod:`service.tracking.speed_profile`): its smoothed pieces and planned speed shared,
    the desired point, its speed and the robot's closest point per candidate.

    Every piece lives in flat tables (a corner's samples one after another, a straight's start and
    direction), so each step is a few gathers over the candidates wherever each one is on the path,
    never a loop over the pieces between the first and the last candidate."""

    def __init__(self, reference: PlannedWaypointPath | Sequence[PlannedWaypointPath], n: int,
                 which: IntArray | None = None) -> None:
        """One reference for every candidate; or several (one rover: the same limits, lag and
        ramps), candidate ``i`` on ``reference[which[i]]``."""
        references = [reference] if isinstance(reference, PlannedWaypointPath) else list(reference)
        first = references[0]
        for other in references[1:]:
            if (other.limits.max_accel_mps2, other.limits.actuator_lag_s, other.limits.speed_smoothing_s,
                    other.tau_s, other.free_lead_m, other.max_lead_m, other.kappa_ahead_s) != (
                    first.limits.max_accel_mps2, first.limits.actuator_lag_s, first.limits.speed_smoothing_s,
                    first.tau_s, first.free_lead_m, first.max_lead_m, first.kappa_ahead_s):
                raise ValueError("batch planned path: the references of one batch need the same acceleration, "
                                 "lag, speed smoothing, start ramp, lead and curvature lead")
        pieces = [p for r in references for p in r.pieces]
        self._pieces = pieces
        counts = [len(r.pieces) for r in references]
        self._ref_base = np.array([sum(counts[:i]) for i in range(len(counts))], dtype=np.int64)
        self._ref_top = self._ref_base + np.array(counts, dtype=np.int64) - 1
        self._ref_length = np.array([r.smooth_length_m for r in references])
        #: Each reference's arc length is shifted apart from the others' for the searches.
        self._ref_shift = np.concatenate([[0.0], np.cumsum(self._ref_length + 1.0)[:-1]])
        self._multi = len(references) > 1
        self._s_start = np.array([p.s_start_m for p in pieces])
        self._s_end = np.array([p.s_end_m for p in pieces])
        self._caps = np.array([c for r in references for c in r.caps_mps])
        self._s_start_shifted = self._s_start + np.repeat(self._ref_shift, counts)
        self._is_corner = np.array([isinstance(p, CornerPiece) for p in pieces])
        self._corner_xy: list[tuple[Array, Array] | None] = []
        # The samples of every piece in one table (a straight: two placeholders, never read for it),
        # and each straight's start and direction (a corner: zeros, never read for it).
        samples: list[tuple[float, float, float, float]] = []
        offset, count, ds, length, straight = [], [], [], [], []
        for p in pieces:
            offset.append(len(samples))
            length.append(p.length_m)
            if isinstance(p, CornerPiece):
                self._corner_xy.append((np.array(p.xs), np.array(p.ys)))
                samples += zip(p.xs, p.ys, p.thetas, p.kappas, strict=True)
                count.append(len(p.xs))
                ds.append(p.ds_m)
                straight.append((0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
            else:
                if p.kappa_radpm != 0.0:
                    raise ValueError("batch planned path: a straight piece with a curvature")
                self._corner_xy.append(None)
                samples += [(p.x_m, p.y_m, p.heading_rad, 0.0)] * 2
                count.append(2)
                ds.append(1.0)
                straight.append((p.x_m, p.y_m, math.cos(p.heading_rad), math.sin(p.heading_rad), p.heading_rad,
                                 p.kappa_radpm))
        self._xs, self._ys, self._thetas, self._kappas = (np.ascontiguousarray(c) for c in np.array(samples).T)
        self._x0, self._y0, self._cos0, self._sin0, self._heading0, self._kappa0 = (
            np.ascontiguousarray(c) for c in np.array(straight).T)
        self._offset, self._count = np.array(offset, dtype=np.int64), np.array(count, dtype=np.int64)
        self._ds, self._length = np.array(ds), np.array(length)
        self.limits = first.limits
        self.kappa_ahead_s = first.kappa_ahead_s
        self.length_m = first.smooth_length_m
        self._block_cache: dict[int, tuple[Array, Array, Array]] = {}
        self._blocks_table()
        tables = [self._speed_table(r.smooth_length_m, int(base), int(top))
                  for r, base, top in zip(references, self._ref_base, self._ref_top, strict=True)]
        # One table for all: each reference's intervals, then a placeholder row for the gap to the next.
        width = max(t[1].shape[1] for t in tables)
        rows: list[IntArray] = []
        for _, table in tables:
            rows += [np.pad(table, ((0, 0), (0, width - table.shape[1])), mode="edge"),
                     table[:1, :1].repeat(width, 1)]
        self._speed_pieces = np.concatenate(rows)
        #: Where a row of the table names a piece its earlier columns do not (the padding repeats them).
        self._speed_new = np.stack([(self._speed_pieces[:, :column] != self._speed_pieces[:, column, None]).all(axis=1)
                                    for column in range(width)], axis=1)
        self._speed_bounds = np.concatenate([t[0] for t in tables])
        self._speed_bounds_shifted = self._speed_bounds + np.repeat(self._ref_shift, [t[0].size for t in tables])
        sizes = [t[0].size for t in tables]
        self._ref_interval_lo = np.array([sum(sizes[:i]) for i in range(len(tables))], dtype=np.int64)
        self._ref_interval_hi = self._ref_interval_lo + np.array(sizes, dtype=np.int64) - 2
        self.tau_s = first.tau_s
        self.free_lead_m, self.max_lead_m = first.free_lead_m, first.max_lead_m
        self.end_snap_m = first.END_SNAP_M
        goals = [r.goal for r in references]
        which = np.zeros(n, dtype=np.int64) if which is None else np.asarray(which, dtype=np.int64)
        self._which = which
        self.goal_x_m: float | Array = np.array([g.x_m for g in goals])[which] if self._multi else goals[0].x_m
        self.goal_y_m: float | Array = np.array([g.y_m for g in goals])[which] if self._multi else goals[0].y_m
        self._rows_of_reference()
        self.s_d_m = np.zeros(n)
        self.s_robot_m = np.zeros(n)
        self._robot_piece = self._base.copy()
        self._v_r = np.zeros(n)
        # The desired point's piece and speed interval, walked on from step to step.
        self._d_piece = self._base.copy()
        self._d_interval = np.broadcast_to(self._interval_lo, (n,)).copy()

    def _rows_of_reference(self) -> None:
        """Each row's reference's figures (scalars for one reference), and the same for the rows
        twice over (the two planned speeds of a step are worked out in one pass)."""
        if not self._multi:
            self._base = np.zeros(self._which.size, dtype=np.int64)
            self._top: int | IntArray = len(self._pieces) - 1
            self._shift: float | Array = 0.0
            self._len_row: float | Array = self.length_m
            self._interval_lo: int | IntArray = 0
            self._interval_hi: int | IntArray = self._speed_bounds.size - 2
        else:
            w = self._which
            self._base, self._top = self._ref_base[w], self._ref_top[w]
            self._shift, self._len_row = self._ref_shift[w], self._ref_length[w]
            self._interval_lo, self._interval_hi = self._ref_interval_lo[w], self._ref_interval_hi[w]
        self._figures_twice = (_twice(self._shift), _twice(self._len_row), _twice(self._base), _twice(self._top),
                               _twice(self._interval_lo), _twice(self._interval_hi))

    def take(self, rows: IntArray) -> None:
        self.s_d_m, self.s_robot_m = self.s_d_m[rows], self.s_robot_m[rows]
        self._robot_piece, self._v_r = self._robot_piece[rows], self._v_r[rows]
        self._d_piece, self._d_interval = self._d_piece[rows], self._d_interval[rows]
        self._which = self._which[rows]
        if self._multi:
            self.goal_x_m, self.goal_y_m = np.asarray(self.goal_x_m)[rows], np.asarray(self.goal_y_m)[rows]
        self._rows_of_reference()

    def _piece_of(self, s_m: Array, hint: IntArray | None = None) -> IntArray:
        if hint is not None:
            return _settle(self._s_start, s_m, hint, self._base, self._top)
        if not self._multi:
            return np.clip(np.searchsorted(self._s_start, s_m, side="right") - 1, 0, len(self._pieces) - 1)
        return _search_rows(self._s_start, self._s_start_shifted, s_m, self._shift, self._base, self._top)

    def _corner_point(self, index: IntArray, along: Array) -> tuple[IntArray, Array]:
        """Where ``along`` falls among each row's corner samples: the flat index of the sample
        before it and the fraction to the next, as :meth:`CornerPiece._index`."""
        position = np.minimum(np.maximum(along, 0.0), self._length[index]) / self._ds[index]
        j = np.minimum(position.astype(np.int64), self._count[index] - 2)
        return self._offset[index] + j, position - j

    def _pose_kappa_at(self, s_m: Array, want_pose: bool = True, want_kappa: bool = True,
                       hint: IntArray | None = None,
                       piece: IntArray | None = None) -> tuple[Array, Array, Array, Array]:
        """``(x, y, theta, kappa)`` on the smoothed path at ``s_m`` (clamped); what is not wanted
        is left empty. ``hint``: a piece near each row's (found faster from there); ``piece``: each
        row's own (of the clamped ``s_m``: not searched again)."""
        s_m = np.minimum(np.maximum(s_m, 0.0), self._len_row)
        index = self._piece_of(s_m, hint) if piece is None else piece
        along = s_m - self._s_start[index]
        g, f = self._corner_point(index, along)
        g_next = g + 1
        corner = self._is_corner[index]

        def between(samples: Array) -> Array:  # the corner's samples about each row, interpolated
            at = samples[g]
            return np.asarray(at + f * (samples[g_next] - at), dtype=np.float64)

        x = y = th = kappa = _EMPTY
        if want_pose:
            x = np.where(corner, between(self._xs), self._x0[index] + along * self._cos0[index])
            y = np.where(corner, between(self._ys), self._y0[index] + along * self._sin0[index])
            th = np.where(corner, between(self._thetas), self._heading0[index])
        if want_kappa:
            kappa = np.where(corner, between(self._kappas), self._kappa0[index])
        return x, y, th, kappa

    def _project_robot(self, x: Array, y: Array) -> None:
        """Each robot's closest point, searched from its last piece on to its desired point's, in
        order (the first closest wins), as the scalar path does."""
        first = self._robot_piece
        last = np.maximum(self._piece_of(self.s_d_m, self._d_piece), first)
        best_sq = np.full(x.shape, np.inf)
        best_s, best_index = self.s_robot_m.copy(), first.copy()
        span = last - first
        for step in range(int(span.max()) + 1):
            live = np.flatnonzero(span >= step)  # the rows with a piece this far on (after the first, few)
            index = first[live] + step
            corner = self._is_corner[index]
            for part, is_corner in ((~corner, False), (corner, True)):
                rows = live[part]
                if rows.size == 0:
                    continue
                i, px, py = index[part], x[rows], y[rows]
                if is_corner:
                    along = (self._closest_samples(i, px, py) - self._offset[i]) * self._ds[i]
                    g, f = self._corner_point(i, along)
                    cx = self._xs[g] + f * (self._xs[g + 1] - self._xs[g])
                    cy = self._ys[g] + f * (self._ys[g + 1] - self._ys[g])
                else:
                    c, s, x0, y0 = self._cos0[i], self._sin0[i], self._x0[i], self._y0[i]
                    along = np.minimum(np.maximum((px - x0) * c + (py - y0) * s, 0.0), self._length[i])
                    cx, cy = x0 + along * c, y0 + along * s
                distance_sq = (px - cx) ** 2 + (py - cy) ** 2
                better = distance_sq < best_sq[rows]
                chosen = rows[better]
                best_sq[chosen] = distance_sq[better]
                best_s[chosen] = self._s_start[i[better]] + along[better]
                best_index[chosen] = i[better]
        self.s_robot_m, self._robot_piece = np.maximum(best_s, self.s_robot_m), best_index

    def _blocks(self, index: int) -> tuple[Array, Array, Array]:
        """A corner's samples in blocks of ``_BLOCK``: each block's centre and radius."""
        cached = self._block_cache.get(index)
        if cached is None:
            xs, ys = self._corner_xy[index]  # type: ignore[misc]
            starts = np.arange(0, xs.size, _BLOCK)
            cx = np.add.reduceat(xs, starts) / np.diff(np.append(starts, xs.size))
            cy = np.add.reduceat(ys, starts) / np.diff(np.append(starts, xs.size))
            block_of = np.arange(xs.size) // _BLOCK
            r = np.zeros(starts.size)
            np.maximum.at(r, block_of, np.hypot(xs - cx[block_of], ys - cy[block_of]))
            cached = (cx, cy, r * (1.0 + 1e-9) + 1e-12)
            self._block_cache[index] = cached
        return cached

    def _blocks_table(self) -> None:
        """Every corner's blocks in one table, a row per piece (padded far away: never nearest,
        never in doubt)."""
        corners = [i for i, c in enumerate(self._is_corner) if c]
        width = max((self._blocks(i)[0].size for i in corners), default=1)
        n_pieces = len(self._pieces)
        self._block_cx = np.full((n_pieces, width), np.inf)
        self._block_cy = np.full((n_pieces, width), np.inf)
        self._block_r = np.zeros((n_pieces, width))
        for i in corners:
            cx, cy, r = self._blocks(i)
            self._block_cx[i, :cx.size], self._block_cy[i, :cy.size], self._block_r[i, :r.size] = cx, cy, r
        self._block_ids = np.arange(width)
        #: Each piece's blocks (a straight: none): a search reads the columns its rows' corners use.
        self._block_count = np.count_nonzero(np.isfinite(self._block_cx), axis=1)
        #: Most corners have about this many blocks (the median): a search splits off the rows on wider ones.
        self._common_blocks = int(np.median(self._block_count[self._is_corner])) if corners else width
        # Each corner's samples followed by 3 blocks' worth of copies of its last one, as rows of
        # three blocks from any sample on: a search window is one row of these (a contiguous copy),
        # and past the corner's end it meets copies of the last sample, never the next piece's.
        window = 3 * _BLOCK
        padded_x, padded_y, self._padded_offset = [], [], np.zeros(n_pieces, dtype=np.int64)
        at = 0
        for i in corners:
            xs, ys = self._corner_xy[i]  # type: ignore[misc]
            self._padded_offset[i] = at
            padded_x += [xs, np.full(window, xs[-1])]
            padded_y += [ys, np.full(window, ys[-1])]
            at += xs.size + window
        self._window_x = np.lib.stride_tricks.sliding_window_view(
            np.concatenate(padded_x) if padded_x else np.zeros(window), window)
        self._window_y = np.lib.stride_tricks.sliding_window_view(
            np.concatenate(padded_y) if padded_y else np.zeros(window), window)

    def _closest_samples(self, index: IntArray, px: Array, py: Array) -> IntArray:
        """The flat index of each point's closest sample of its own corner ``index``: the first
        smallest squared distance, as :meth:`CornerPiece.closest_along_m`'s loop finds it. Searched
        in the three blocks about the nearest block centre; a point for which any other block could
        hold a sample as close (by its centre's distance less its radius) is searched in full. Only
        the block columns of the widest of these corners are read (the table's padding past a
        corner's own blocks is never nearest, never in doubt); the rows on corners wider than most
        are searched apart, so that the others read no more columns than most corners have."""
        counts = self._block_count[index]
        width = int(counts.max())
        common = counts <= self._common_blocks
        if width > self._common_blocks and common.any():
            best = np.empty(index.size, dtype=np.int64)
            for part in (common, ~common):
                best[part] = self._closest_samples(index[part], px[part], py[part])
            return best
        centre_dx = self._block_cx[:, :width][index] - px[:, None]
        centre_dy = self._block_cy[:, :width][index] - py[:, None]
        to_centre_sq = centre_dx * centre_dx + centre_dy * centre_dy
        nearest = np.argmin(to_centre_sq, axis=1)
        first_block = np.maximum(nearest - 1, 0)
        window_start = self._padded_offset[index] + first_block * _BLOCK
        d_sq = (self._window_x[window_start] - px[:, None]) ** 2 + (self._window_y[window_start] - py[:, None]) ** 2
        pick = np.argmin(d_sq, axis=1)
        rows = np.arange(px.size)
        best_sq = d_sq[rows, pick]
        # (a copy of the last sample past the end is the last sample: the first of them is picked)
        best = np.minimum(first_block * _BLOCK + pick, self._count[index] - 1) + self._offset[index]
        blocks = self._block_ids[:width]
        in_window = (blocks >= first_block[:, None]) & (blocks <= first_block[:, None] + 2)
        # A block could hold a sample as close when its centre is within that distance plus its radius.
        reach = np.sqrt(best_sq)[:, None] * (1.0 + 1e-9) + 1e-12 + self._block_r[:, :width][index]
        unsure = np.flatnonzero(np.any(~in_window & (to_centre_sq <= reach * reach), axis=1))
        for i in np.unique(index[unsure]):
            rows_i = unsure[index[unsure] == i]
            cxs, cys = self._corner_xy[int(i)]  # type: ignore[misc]
            full = (cxs[None, :] - px[rows_i, None]) ** 2 + (cys[None, :] - py[rows_i, None]) ** 2
            best[rows_i] = np.argmin(full, axis=1) + self._offset[i]
        return np.asarray(best, dtype=np.int64)

    def _closest_sample(self, index: int, px: Array, py: Array) -> IntArray:
        """The index of each point's closest sample of the corner ``index`` (see :meth:`_closest_samples`)."""
        pieces = np.full(px.shape, index, dtype=np.int64)
        return np.asarray(self._closest_samples(pieces, px, py) - self._offset[index], dtype=np.int64)

    def _speed_table(self, length_m: float, base: int, top: int) -> tuple[Array, IntArray]:
        """Which pieces can set the planned speed, per short interval of arc length: a piece's
        braking, cap or accelerating curve is monotonic between the pieces' ends, so its least
        and greatest over an interval are at the interval's ends; a piece whose least is above
        another's greatest (or the stop's) never sets the speed there and is left out. The
        minimum over the rest is the minimum over all: exact."""
        a, lag = self.limits.max_accel_mps2, self.limits.actuator_lag_s
        s_start, s_end, caps = self._s_start[base:top + 1], self._s_end[base:top + 1], self._caps[base:top + 1]
        ends = np.concatenate([s_start, s_end, [0.0, length_m],
                               np.linspace(0.0, length_m, int(length_m / _SPEED_INTERVAL_M) + 2)])
        bounds = np.unique(np.clip(ends, 0.0, length_m))
        if bounds.size < 2:
            bounds = np.array([0.0, length_m])
        lo_s, hi_s = bounds[:-1], bounds[1:]
        mid = 0.5 * (lo_s + hi_s)

        def limit(s: Array, case_s: Array) -> Array:  # (intervals, pieces), each piece's curve by its case
            s, case_s = s[:, None], case_s[:, None]
            behind = s_end <= case_s
            inside = ~behind & (s_start <= case_s)
            return np.where(behind, _accelerating_speed(s - s_end, caps, a),
                            np.where(inside, caps, _braking_speed(s_start - s, caps, a, lag)))

        at_lo, at_hi = limit(lo_s, mid), limit(hi_s, mid)
        least, greatest = np.minimum(at_lo, at_hi), np.maximum(at_lo, at_hi)
        stop = np.maximum(_braking_speed(length_m - lo_s, 0.0, a, lag), _braking_speed(length_m - hi_s, 0.0, a, lag))
        ceiling = np.minimum(stop, greatest.min(axis=1))
        with np.errstate(invalid="ignore"):
            keep = ~(least > ceiling[:, None] * (1.0 + 1e-9) + 1e-9)
        keep[:, 0] |= ~keep.any(axis=1)  # (any piece may stand in: it is one of the minimum's terms)
        width = int(keep.sum(axis=1).max())
        table = np.empty((keep.shape[0], width), dtype=np.int64)
        for row, kept in enumerate(keep):
            ids = np.flatnonzero(kept)
            table[row, :ids.size], table[row, ids.size:] = ids + base, ids[0] + base
        return bounds, table

    def planned_speed(self, s_m: Array) -> Array:
        """:func:`service.tracking.speed_profile.planned_speed_mps` per candidate (only the pieces
        that can set it about each ``s_m``: see :meth:`_speed_table`). With several references,
        ``s_m`` has a value per candidate."""
        return self._planned_speed(s_m, self._shift, self._len_row, self._base, self._top, self._interval_lo,
                                   self._interval_hi)

    def _planned_speed(self, s_m: Array, shift: float | Array, length: float | Array, base: int | IntArray,
                       top: int | IntArray, lo: int | IntArray, hi: int | IntArray,
                       interval: IntArray | None = None) -> Array:
        """``interval``: each row's interval of the speed table, known (not searched again)."""
        a, lag = self.limits.max_accel_mps2, self.limits.actuator_lag_s
        speed = _braking_speed(length - s_m, 0.0, a, lag)
        if interval is None and self._multi:
            interval = _search_rows(self._speed_bounds, self._speed_bounds_shifted, s_m, shift, lo, hi)
        elif interval is None:
            interval = np.clip(np.searchsorted(self._speed_bounds, s_m, side="right") - 1, lo, hi)
        candidates = self._speed_pieces[interval]
        new = self._speed_new[interval]
        for column in range(candidates.shape[1]):  # (a row's padding repeats its pieces: each is taken once)
            rows = np.flatnonzero(new[:, column])
            speed[rows] = np.minimum(speed[rows], self._piece_limit(candidates[rows, column], s_m[rows], a, lag))
        on_path = (s_m >= 0.0) & (s_m <= length)
        if not on_path.all():  # off the path (never while tracking): every piece of its reference
            off = np.flatnonzero(~on_path)
            base_off, top_off = np.broadcast_to(base, s_m.shape)[off], np.broadcast_to(top, s_m.shape)[off]
            for j in range(len(self._pieces)):
                mine = (j >= base_off) & (j <= top_off)
                limit = self._piece_limit(np.full(off.size, j), s_m[off], a, lag)
                speed[off] = np.where(mine, np.minimum(speed[off], limit), speed[off])
        return np.maximum(speed, 0.0)

    def _piece_limit(self, j: IntArray, s_m: Array, a: float, lag: float) -> Array:
        s_start, s_end, cap = self._s_start[j], self._s_end[j], self._caps[j]
        behind = s_end <= s_m
        inside = ~behind & (s_start <= s_m)
        return np.where(behind, _accelerating_speed(s_m - s_end, cap, a),
                        np.where(inside, cap, _braking_speed(s_start - s_m, cap, a, lag)))

    def sample(self, k: int, t_s: float, dt_s: float, x_m: Array, y_m: Array) -> BatchDesired:
        length = self._len_row
        self.s_d_m = np.minimum(length, self.s_d_m + self._v_r * dt_s)
        self._project_robot(x_m, y_m)
        self.s_d_m = np.minimum(np.minimum(np.maximum(self.s_d_m, self.s_robot_m), self.s_robot_m + self.max_lead_m),
                                length)
        snap = np.minimum(length - self.s_d_m, length - self.s_robot_m) < self.end_snap_m
        self.s_d_m = np.where(snap, length, self.s_d_m)
        lead = self.s_d_m - self.s_robot_m
        smoothing_s = self.limits.speed_smoothing_s
        ahead_m = np.minimum(self.s_d_m + self._v_r * smoothing_s, length)
        free, most = self.free_lead_m, self.max_lead_m
        with np.errstate(divide="ignore", invalid="ignore"):  # most == free: np.where never picks the ramp
            lead_factor = np.where(lead <= free, 1.0, np.where(lead >= most, 0.0, (most - lead) / (most - free)))
        self._d_interval = _settle(self._speed_bounds, self.s_d_m, self._d_interval, self._interval_lo,
                                   self._interval_hi)
        ahead_interval = _settle(self._speed_bounds, ahead_m, self._d_interval, self._interval_lo, self._interval_hi)
        # The planned speed ahead and at the desired point, in one pass (the rows twice over).
        both = self._planned_speed(np.concatenate([ahead_m, self.s_d_m]), *self._figures_twice,
                                   interval=np.concatenate([ahead_interval, self._d_interval]))
        planned = np.minimum(both[:ahead_m.size], both[ahead_m.size:])
        target = planned * _start_ramp(t_s, self.tau_s) * lead_factor
        if smoothing_s <= 0.0:
            self._v_r = target
        else:
            self._v_r = self._v_r + (target - self._v_r) * (1.0 - math.exp(-dt_s / smoothing_s))
        self._d_piece = self._piece_of(np.minimum(np.maximum(self.s_d_m, 0.0), length), self._d_piece)
        _, _, _, kappa = self._pose_kappa_at(np.minimum(self.s_d_m + self._v_r * self.kappa_ahead_s, length),
                                             want_pose=False, hint=self._d_piece)
        x, y, th, _ = self._pose_kappa_at(self.s_d_m, want_kappa=False, piece=self._d_piece)
        return BatchDesired(x, y, th, self._v_r, self._v_r * kappa, self.s_d_m >= length)


_Figure = TypeVar("_Figure", float | Array, int | IntArray)


def _twice(value: _Figure) -> _Figure:
    """Per-row figures for the rows twice over (one for all stays one)."""
    return np.concatenate([value, value]) if isinstance(value, np.ndarray) else value


def _settle(starts: Array, s_m: Array, index: IntArray, lo: int | IntArray, hi: int | IntArray) -> IntArray:
    """Per row, the last index ``i`` in ``lo..hi`` with ``starts[i] <= s`` (``lo`` if none): what
    ``np.searchsorted(starts, s, side="right") - 1`` gives within each row's own run of ``starts``,
    walked to from ``index`` (the row's answer of the step before: a step or two away; far cheaper
    than a search of unsorted values)."""
    index = np.minimum(np.maximum(index, lo), hi)
    while True:
        back = (index > lo) & (starts[index] > s_m)
        if not back.any():
            break
        index = index - back
    while True:
        on = (index < hi) & (starts[np.minimum(index + 1, hi)] <= s_m)
        if not on.any():
            break
        index = index + on
    return np.asarray(index, dtype=np.int64)


def _search_rows(starts: Array, shifted_starts: Array, s_m: Array, shift: float | Array, lo: int | IntArray,
                 hi: int | IntArray) -> IntArray:
    """Per row, the last index ``i`` in ``lo..hi`` with ``starts[i] <= s`` (``lo`` if none): what
    ``np.searchsorted(starts, s, side="right") - 1`` gives within each row's own run of ``starts``.
    Searched among the shifted values (each reference's run of arc length apart from the others');
    the comparisons on the unshifted ones then settle a row that the shift's rounding put one off."""
    return _settle(starts, s_m, np.searchsorted(shifted_starts, s_m + shift, side="right") - 1, lo, hi)


class BatchPredictor:
    """The pose predictor over the actuator's lag (:mod:`service.tracking.predictor`, as
    :class:`service.tracking.tracker.Tracker` uses it), its model's twist per candidate."""

    def __init__(self, lag_s: float, n: int) -> None:
        self.params = PredictorParams.of(lag_s)
        self.v_mps, self.w_radps = np.zeros(n), np.zeros(n)

    def take(self, rows: IntArray) -> None:
        self.v_mps, self.w_radps = self.v_mps[rows], self.w_radps[rows]

    def predict(self, x_m: Array, y_m: Array, theta_rad: Array, u_v_mps: Array, u_w_radps: Array,
                dt_s: float) -> tuple[Array, Array, Array]:
        p = self.params
        self.v_mps, self.w_radps = lagged_twist(self.v_mps, self.w_radps, u_v_mps, u_w_radps,
                                                math.exp(-dt_s / p.lag_s))
        x, y, theta = predict_pose(x_m, y_m, theta_rad, self.v_mps, self.w_radps, u_v_mps, u_w_radps, p,
                                   np.cos, np.sin)
        return x, y, wrap_angle_rad(theta)


def _braking_speed(distance_m: Array, v_end_mps: float | Array, accel_mps2: float, lag_s: float) -> Array:
    d = np.maximum(distance_m, 0.0)
    if math.isinf(accel_mps2):
        return np.full_like(d, math.inf) if lag_s == 0.0 else v_end_mps + d / lag_s
    aT = accel_mps2 * lag_s
    return -aT + np.sqrt(aT * aT + 2.0 * accel_mps2 * (d + v_end_mps * lag_s) + v_end_mps * v_end_mps)


def _accelerating_speed(distance_m: Array, v_start_mps: float | Array, accel_mps2: float) -> Array:
    if math.isinf(accel_mps2):
        return np.full_like(distance_m, math.inf)
    return np.sqrt(v_start_mps * v_start_mps + 2.0 * accel_mps2 * np.maximum(distance_m, 0.0))


def batch_reference(reference: Reference, n: int, dt_s: float, n_steps: int) -> BatchReference:
    """The batch form of a scalar reference (fresh: at its start)."""
    if isinstance(reference, PlannedWaypointPath):
        return BatchPlannedPath(reference, n)
    if isinstance(reference, WaypointPath):
        return BatchWaypointPath(reference, n)
    if isinstance(reference, Trajectory):
        return BatchTrajectory(reference, n, dt_s, n_steps)
    raise TypeError(f"no batch form of the reference {type(reference).__name__}")


# --- the distance to the path itself (service.tracking.geometry.PathTracker) ----------------------


class BatchPathDistance:
    """Each candidate's distance to a polyline, searched from the segment of its last closest point
    (the path's start at first) to ``window_m`` of arc length ahead of it, as :class:`PathTracker`
    does. Several polylines: candidate ``i`` measured against ``path[which[i]]``."""

    def __init__(self, path: Polyline | Sequence[Polyline], n: int, window_m: float = 3.0,
                 which: IntArray | None = None, direct_segments: int | None = None) -> None:
        """``direct_segments``: the most segments a run of rows on one polyline is measured against
        one segment at a time (see :meth:`_measure_direct`; a run of :data:`_DIRECT_MIN_ROWS` rows
        or more); 0: always anchored; None: :data:`_DIRECT_SEGMENTS`."""
        paths = [path] if isinstance(path, Polyline) else list(path)
        self.direct_segments = _DIRECT_SEGMENTS if direct_segments is None else direct_segments
        self._ax = np.array([p[0] for q in paths for p in q.points[:-1]])
        self._ay = np.array([p[1] for q in paths for p in q.points[:-1]])
        headings = np.array([h for q in paths for h in q.headings_rad])
        self._ux, self._uy = np.cos(headings), np.sin(headings)
        self._len = np.array([length for q in paths for length in q.lengths_m])
        self._start = np.array([start for q in paths for start in q.starts_m])
        counts = [len(q.lengths_m) for q in paths]
        self._ref_base = np.array([sum(counts[:i]) for i in range(len(paths))], dtype=np.int64)
        self._ref_top = self._ref_base + np.array(counts, dtype=np.int64) - 1
        self._which = np.zeros(n, dtype=np.int64) if which is None else np.asarray(which, dtype=np.int64)
        self._runs = _runs_of(self._which)
        self.window_m = window_m
        self.s_m = np.zeros(n)
        self._first = True
        # Set by the first search (see distance()).
        self._anchor: IntArray = np.zeros(n, dtype=np.int64)
        self._span: IntArray = np.zeros((n, 2), dtype=np.int64)
        self._margin_m, self._moved_m, self._x, self._y = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)

    def take(self, rows: IntArray) -> None:
        self.s_m = self.s_m[rows]
        self._which = self._which[rows]
        self._runs = _runs_of(self._which)
        if not self._first:
            self._anchor, self._margin_m, self._moved_m = self._anchor[rows], self._margin_m[rows], self._moved_m[rows]
            self._span, self._x, self._y = self._span[rows], self._x[rows], self._y[rows]

    def _distances_sq(self, x: Array, y: Array, index: IntArray) -> tuple[Array, Array]:
        """The squared distance of each row's point to the segments ``index`` (N, K), and where
        along each the closest point is."""
        ax, ay, ux, uy = self._ax[index], self._ay[index], self._ux[index], self._uy[index]
        rel_x, rel_y = x[:, None] - ax, y[:, None] - ay
        along = np.minimum(np.maximum(rel_x * ux + rel_y * uy, 0.0), self._len[index])
        dx, dy = rel_x - along * ux, rel_y - along * uy
        return dx * dx + dy * dy, along

    def distance(self, x: Array, y: Array) -> Array:
        """The unsigned distance of each ``(x, y)`` to the path; moves each closest point on.

        Exact, and mostly cheap, three ways. A large run of rows on one polyline with few segments
        in its windows is measured one segment at a time (:meth:`_measure_direct`); a row of a
        smaller run with few segments in its own window measures them, gathered
        (:meth:`_closest_gathered`). Any other row is anchored: after a search of its whole
        window, it is anchored at the closest segment, with the margin by which every segment of
        the window but the anchor and its two neighbours is farther. A point that moves by ``d``
        changes each distance by at most ``d``: until the row has moved by half that margin in all
        (and while its window keeps the same segments), its closest segment is among those three,
        and only they are measured."""
        base, top = self._ref_base[self._which], self._ref_top[self._which]
        if self._first:
            first = base
            last = _settle(self._start, np.full(x.size, self.window_m), base, base, top)
            self._anchor, self._margin_m = first.copy(), np.zeros(x.size)
            self._moved_m = np.zeros(x.size)
        else:
            first = _settle(self._start, self.s_m - VERTEX_M, self._span[:, 0], base, top)
            last = _settle(self._start, self.s_m + self.window_m, self._span[:, 1], base, top)
        best_sq: Array = np.empty(x.shape)
        best_s: Array = np.empty(x.shape)
        anchored = self._measure_direct(x, y, first, last, best_sq, best_s)
        if anchored is None:  # (a row measured directly is searched in full when next anchored: no margin kept)
            self._first = False
            self._span, self._x, self._y = np.stack([first, last], axis=1), x.copy(), y.copy()
            self.s_m = best_s
            return np.asarray(np.sqrt(best_sq), dtype=np.float64)
        if self._first:
            full = np.ones(x.shape, dtype=bool)
            self._first = False
        else:
            self._moved_m += np.hypot(x - self._x, y - self._y)
            full = ~(2.0 * self._moved_m + 1e-12 < self._margin_m)
            full |= (first != self._span[:, 0]) | (last != self._span[:, 1])
        self._span, self._x, self._y = np.stack([first, last], axis=1), x.copy(), y.copy()
        full &= anchored
        rows = np.arange(x.size)
        # The anchored rows: the anchor and its neighbours within the window, in order (the first smallest wins).
        near = np.flatnonzero(anchored & ~full)
        if near.size:
            index = self._anchor[near, None] + np.arange(-1, 2)
            outside = (index < first[near, None]) | (index > last[near, None])
            index = np.minimum(np.maximum(index, 0), self._len.size - 1)
            distance_sq, along = self._distances_sq(x[near], y[near], index)
            distance_sq[outside] = np.inf
            best = np.argmin(distance_sq, axis=1)
            r = rows[:near.size]
            best_sq[near] = distance_sq[r, best]
            best_s[near] = self._start[index[r, best]] + along[r, best]
        # The others: each row's whole span of segments, (N, K), then anchored anew.
        again = np.flatnonzero(full)
        if again.size:
            f, l_ = first[again], last[again]
            width = int((l_ - f).max()) + 1
            index = f[:, None] + np.arange(width)
            outside = index > l_[:, None]
            index = np.minimum(index, self._len.size - 1)
            distance_sq, along = self._distances_sq(x[again], y[again], index)
            distance_sq[outside] = np.inf
            best = np.argmin(distance_sq, axis=1)
            r = rows[:again.size]
            best_sq[again] = distance_sq[r, best]
            best_s[again] = self._start[index[r, best]] + along[r, best]
            anchor = index[r, best]
            self._anchor[again] = anchor
            neighbour = np.abs(index - anchor[:, None]) <= 1
            others = np.where(neighbour | outside, np.inf, distance_sq).min(axis=1)
            with np.errstate(invalid="ignore"):
                self._margin_m[again] = np.sqrt(others) - np.sqrt(best_sq[again])
            self._moved_m[again] = 0.0
        self.s_m = best_s
        return np.asarray(np.sqrt(best_sq), dtype=np.float64)

    def _measure_direct(self, x: Array, y: Array, first: IntArray, last: IntArray, best_sq: Array,
                        best_s: Array) -> BoolArray | None:
        """Each run of rows on one polyline whose windows together hold at most ``direct_segments``
        segments: measured against each of those segments in turn, in order (the first smallest
        wins), the segment's figures scalars: a handful of passes over the run's rows per segment,
        no gathers. Those rows' squared distances and arc lengths go into ``best_sq`` and ``best_s``,
        and they will be searched in full when next anchored. Returns the rows left to the anchored
        search (None: none)."""
        anchored: BoolArray | None = None
        for start, stop in self._runs:
            lo = hi = 0
            direct = stop - start >= _DIRECT_MIN_ROWS
            if direct:
                lo, hi = int(first[start:stop].min()), int(last[start:stop].max())
                direct = hi - lo + 1 <= self.direct_segments
            if not direct:
                if anchored is None:
                    anchored = np.zeros(x.size, dtype=bool)
                anchored[start:stop] = True
                continue
            best_sq[start:stop] = np.inf
            best_s[start:stop] = np.nan
            _closest_on_segments(x[start:stop], y[start:stop], lo, hi, first[start:stop], last[start:stop],
                                 (self._ax, self._ay, self._ux, self._uy, self._len, self._start),
                                 best_sq[start:stop], best_s[start:stop])
            self._margin_m[start:stop] = 0.0
        if anchored is None:
            return None
        # The rows of small runs whose own windows are narrow: each row's segments in turn, gathered.
        narrow = anchored & (last - first < self.direct_segments)
        rows = np.flatnonzero(narrow)
        if rows.size:
            best_sq[rows], best_s[rows] = self._closest_gathered(x[rows], y[rows], first[rows], last[rows])
            self._margin_m[rows] = 0.0
            anchored &= ~narrow
        return anchored if anchored.any() else None

    def _closest_gathered(self, x: Array, y: Array, first: IntArray, last: IntArray) -> tuple[Array, Array]:
        """Each point's squared distance to its own segments ``first..last`` and the arc length of
        its closest point, the segments taken in order (the first smallest wins; past a row's last
        segment its last is measured again, never closer), each one's figures gathered per row."""
        best_sq, best_s = np.full(x.size, np.inf), np.full(x.size, np.nan)
        rel_x, rel_y, along, dx, dy, d_sq = np.empty((6, x.size))
        better = np.empty(x.size, dtype=bool)
        for step in range(int((last - first).max()) + 1):
            j = np.minimum(first + step, last)
            ux, uy = self._ux[j], self._uy[j]
            np.subtract(x, self._ax[j], out=rel_x)
            np.subtract(y, self._ay[j], out=rel_y)
            np.multiply(rel_x, ux, out=along)  # along = rel_x ux + rel_y uy, clamped to the segment
            np.add(along, np.multiply(rel_y, uy, out=dy), out=along)
            np.minimum(np.maximum(along, 0.0, out=along), self._len[j], out=along)
            np.subtract(rel_x, np.multiply(along, ux, out=dx), out=dx)
            np.subtract(rel_y, np.multiply(along, uy, out=dy), out=dy)
            np.add(np.multiply(dx, dx, out=d_sq), np.multiply(dy, dy, out=dy), out=d_sq)
            np.less(d_sq, best_sq, out=better)
            np.copyto(best_sq, d_sq, where=better)
            np.copyto(best_s, np.add(along, self._start[j], out=along), where=better)
        return best_sq, best_s


def _closest_on_segments(x: Array, y: Array, lo: int, hi: int, first: IntArray, last: IntArray,
                         segments: tuple[Array, Array, Array, Array, Array, Array], best_sq: Array, best_s: Array,
                         best_index: IntArray | None = None) -> None:
    """Each point's closest point on its own segments ``first..last`` (within ``lo..hi``), in order
    (the first smallest wins), as :meth:`Polyline.project`'s loop: one segment at a time, its
    figures ``(ax, ay, ux, uy, length, start)`` scalars, a dozen in-place passes over the points
    per segment. Where a segment is closer than ``best_sq``, it updates ``best_sq``, ``best_s``
    (the arc length there) and ``best_index`` (in place)."""
    ax, ay, ux, uy, length, start = segments
    rel_x, rel_y, along, dx, dy, d_sq = np.empty((6, x.size))
    better = np.empty(x.size, dtype=bool)
    for j in range(lo, hi + 1):
        u_x, u_y = ux[j], uy[j]
        np.subtract(x, ax[j], out=rel_x)
        np.subtract(y, ay[j], out=rel_y)
        np.multiply(rel_x, u_x, out=along)  # along = rel_x ux + rel_y uy, clamped to the segment
        np.add(along, np.multiply(rel_y, u_y, out=dy), out=along)
        np.minimum(np.maximum(along, 0.0, out=along), length[j], out=along)
        np.subtract(rel_x, np.multiply(along, u_x, out=dx), out=dx)
        np.subtract(rel_y, np.multiply(along, u_y, out=dy), out=dy)
        np.add(np.multiply(dx, dx, out=d_sq), np.multiply(dy, dy, out=dy), out=d_sq)
        np.less(d_sq, best_sq, out=better)
        if not (int(first.max()) <= j <= int(last.min())):  # a point whose segments leave j out
            better &= (first <= j) & (j <= last)
        np.copyto(best_sq, d_sq, where=better)
        np.copyto(best_s, np.add(along, start[j], out=along), where=better)
        if best_index is not None:
            np.copyto(best_index, j, where=better)


def _runs_of(which: IntArray) -> list[tuple[int, int]]:
    """The runs of rows of one value of ``which``: ``(start, stop)`` each."""
    edges = np.flatnonzero(np.diff(which)) + 1
    bounds = [0, *edges.tolist(), int(which.size)]
    return [(a, b) for a, b in itertools.pairwise(bounds) if b > a]
