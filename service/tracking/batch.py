"""The tracker's math for N candidates at once: numpy arrays, one element per candidate.

The same equations as the scalar tracker (:mod:`service.tracking.control`, ``limits``,
``kinematics``, ``paths``), written over arrays and in the same order of operations, so that
one candidate reproduces the scalar tracker to rounding. Each candidate has its own gains and
its own rover limits; the reference's geometry and profile are shared by the batch (its
state, where it has one, is per candidate). Pure: no I/O, no globals.

The lock-step runner that drives this against a batched plant is :mod:`sim.batch`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
import numpy.typing as npt

from service.tracking.geometry import Polyline
from service.tracking.paths import PlannedWaypointPath, Reference, Trajectory, WaypointPath
from service.tracking.predictor import PredictorParams, lagged_twist, predict_pose
from service.tracking.speed_profile import CornerPiece, Piece

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

ControllerKind = Literal["discrete", "neurodynamic", "backstepping"]
_TWO_PI = 2.0 * math.pi
_SMALL_DTHETA_RAD = 1e-6  # as service.tracking.kinematics
#: Samples per block in the search for the closest point of a corner's curve.
_BLOCK = 16


def wrap_angle_rad(angle_rad: Array) -> Array:
    """:func:`service.tracking.types.wrap_angle_rad` over an array: into [-pi, pi)."""
    return np.mod(angle_rad + math.pi, _TWO_PI) - math.pi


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
    abs_v, abs_w = np.abs(v_c), np.abs(w_c)
    scale = np.where(abs_v > limits.max_speed_mps, np.minimum(1.0, limits.max_speed_mps / abs_v), 1.0)
    scale = np.where(abs_w > limits.max_turn_rate_radps,
                     np.minimum(scale, limits.max_turn_rate_radps / abs_w), scale)
    fastest_wheel_radps = (abs_v + 0.5 * limits.track_width_m * abs_w) / limits.wheel_radius_m
    scale = np.where(fastest_wheel_radps > limits.max_wheel_speed_radps,
                     np.minimum(scale, limits.max_wheel_speed_radps / fastest_wheel_radps), scale)
    v_sat, w_sat = v_c * scale, w_c * scale
    dv, dw = v_sat - v_prev, w_sat - w_prev
    abs_dv, abs_dw = np.abs(dv), np.abs(dw)
    room_v, room_w = limits.max_accel_mps2 * dt_s, limits.max_ang_accel_radps2 * dt_s
    fraction = np.where(abs_dv > room_v, np.minimum(1.0, room_v / abs_dv), 1.0)
    fraction = np.where(abs_dw > room_w, np.minimum(fraction, room_w / abs_dw), fraction)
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
    small = np.abs(half) < _SMALL_DTHETA_RAD
    with np.errstate(invalid="ignore", divide="ignore"):
        chord_factor = np.where(small, 1.0 - half * half / 6.0, np.sin(half) / half)
    distance_m = v_mps * dt_s * chord_factor
    mean_heading_rad = theta_rad + half
    return (x_m + distance_m * np.cos(mean_heading_rad), y_m + distance_m * np.sin(mean_heading_rad),
            wrap_angle_rad(theta_rad + dtheta_rad))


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
    goal_x_m: float
    goal_y_m: float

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
        self.goal_x_m, self.goal_y_m = goal.x_m, goal.y_m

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
        self.goal_x_m, self.goal_y_m = goal.x_m, goal.y_m
        self.s_d_m = np.zeros(n)
        self.s_robot_m = np.zeros(n)
        self._robot_segment = np.zeros(n, dtype=np.int64)
        self._v_r = np.zeros(n)

    def take(self, rows: IntArray) -> None:
        self.s_d_m, self.s_robot_m = self.s_d_m[rows], self.s_robot_m[rows]
        self._robot_segment, self._v_r = self._robot_segment[rows], self._v_r[rows]

    def _segment_of(self, s_m: Array) -> IntArray:
        return np.maximum(np.searchsorted(self._start, s_m, side="right") - 1, 0)

    def _project_robot(self, x: Array, y: Array) -> None:
        best_sq = np.full(x.shape, np.inf)
        best_s, best_index = self.s_robot_m.copy(), self._robot_segment.copy()
        last = np.maximum(self._segment_of(self.s_d_m), self._robot_segment)
        for index in range(int(self._robot_segment.min()), int(last.max()) + 1):
            ax, ay, ux, uy = self._ax[index], self._ay[index], self._ux[index], self._uy[index]
            length = self._len[index]
            along = np.clip((x - ax) * ux + (y - ay) * uy, 0.0, length)
            dx, dy = x - ax - along * ux, y - ay - along * uy
            distance_sq = dx * dx + dy * dy
            better = (distance_sq < best_sq) & (index >= self._robot_segment) & (index <= last)
            best_sq = np.where(better, distance_sq, best_sq)
            best_s = np.where(better, self._start[index] + along, best_s)
            best_index = np.where(better, index, best_index)
        self.s_robot_m, self._robot_segment = best_s, best_index

    def pose_at(self, s_m: Array) -> tuple[Array, Array, Array]:
        s_m = np.minimum(np.maximum(s_m, 0.0), self.length_m)
        index = self._segment_of(s_m)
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
        x, y, th = self.pose_at(self.s_d_m)
        return BatchDesired(x, y, th, self._v_r, np.zeros_like(x_m), self.s_d_m >= length)


class BatchPlannedPath:
    """The planned waypoint path (:class:`service.tracking.paths.PlannedWaypointPath`, the speed
    profile of :mod:`service.tracking.speed_profile`): its smoothed pieces and planned speed shared,
    the desired point, its speed and the robot's closest point per candidate."""

    def __init__(self, reference: PlannedWaypointPath, n: int) -> None:
        pieces = reference.pieces
        self._pieces = pieces
        self._s_start = np.array([p.s_start_m for p in pieces])
        self._s_end = np.array([p.s_end_m for p in pieces])
        self._caps = np.array(reference.caps_mps)
        self._is_corner = [isinstance(p, CornerPiece) for p in pieces]
        # Every piece's samples in one table (a straight: its two ends), for the posture lookup.
        self._corner_xy: list[tuple[Array, Array] | None] = []
        for p in pieces:
            if isinstance(p, CornerPiece):
                self._corner_xy.append((np.array(p.xs), np.array(p.ys)))
            else:
                if p.kappa_radpm != 0.0:
                    raise ValueError("batch planned path: a straight piece with a curvature")
                self._corner_xy.append(None)
        self.limits = reference.limits
        self.kappa_ahead_s = reference.kappa_ahead_s
        self.length_m = reference.smooth_length_m
        self._reach_lo, self._reach_hi = self._reach()
        self._block_cache: dict[int, tuple[Array, Array, Array]] = {}
        self.tau_s = reference.tau_s
        self.free_lead_m, self.max_lead_m = reference.free_lead_m, reference.max_lead_m
        self.end_snap_m = reference.END_SNAP_M
        goal = reference.goal
        self.goal_x_m, self.goal_y_m = goal.x_m, goal.y_m
        self.s_d_m = np.zeros(n)
        self.s_robot_m = np.zeros(n)
        self._robot_piece = np.zeros(n, dtype=np.int64)
        self._v_r = np.zeros(n)

    def take(self, rows: IntArray) -> None:
        self.s_d_m, self.s_robot_m = self.s_d_m[rows], self.s_robot_m[rows]
        self._robot_piece, self._v_r = self._robot_piece[rows], self._v_r[rows]

    def _piece_of(self, s_m: Array) -> IntArray:
        return np.clip(np.searchsorted(self._s_start, s_m, side="right") - 1, 0, len(self._pieces) - 1)

    def _pose_kappa_at(self, s_m: Array) -> tuple[Array, Array, Array, Array]:
        """``(x, y, theta, kappa)`` on the smoothed path at ``s_m`` (clamped)."""
        s_m = np.minimum(np.maximum(s_m, 0.0), self.length_m)
        index = self._piece_of(s_m)
        x, y, th, kappa = (np.empty_like(s_m) for _ in range(4))
        for i in np.unique(index):
            where = index == i
            piece = self._pieces[int(i)]
            along = s_m[where] - piece.s_start_m
            if isinstance(piece, CornerPiece):
                position = np.minimum(np.maximum(along, 0.0), piece.length_m) / piece.ds_m
                j = np.minimum(position.astype(np.int64), len(piece.xs) - 2)
                f = position - j
                xs, ys = self._corner_xy[int(i)]  # type: ignore[misc]
                ts, ks = np.array(piece.thetas), np.array(piece.kappas)
                x[where] = xs[j] + f * (xs[j + 1] - xs[j])
                y[where] = ys[j] + f * (ys[j + 1] - ys[j])
                th[where] = ts[j] + f * (ts[j + 1] - ts[j])
                kappa[where] = ks[j] + f * (ks[j + 1] - ks[j])
            else:
                assert isinstance(piece, Piece)
                x[where] = piece.x_m + along * math.cos(piece.heading_rad)
                y[where] = piece.y_m + along * math.sin(piece.heading_rad)
                th[where] = piece.heading_rad
                kappa[where] = piece.kappa_radpm
        return x, y, th, kappa

    def _project_robot(self, x: Array, y: Array) -> None:
        last = np.maximum(self._piece_of(self.s_d_m), self._robot_piece)
        best_sq = np.full(x.shape, np.inf)
        best_s, best_index = self.s_robot_m.copy(), self._robot_piece.copy()
        for index in range(int(self._robot_piece.min()), int(last.max()) + 1):
            in_range = (index >= self._robot_piece) & (index <= last)
            if not in_range.any():
                continue
            piece = self._pieces[index]
            rows = np.flatnonzero(in_range)
            px, py = x[rows], y[rows]
            if isinstance(piece, CornerPiece):
                xs, ys = self._corner_xy[index]  # type: ignore[misc]
                along = self._closest_sample(index, px, py) * piece.ds_m
                position = np.minimum(np.maximum(along, 0.0), piece.length_m) / piece.ds_m
                j = np.minimum(position.astype(np.int64), len(piece.xs) - 2)
                f = position - j
                cx, cy = xs[j] + f * (xs[j + 1] - xs[j]), ys[j] + f * (ys[j + 1] - ys[j])
            else:
                c, s = math.cos(piece.heading_rad), math.sin(piece.heading_rad)
                along = np.minimum(np.maximum((px - piece.x_m) * c + (py - piece.y_m) * s, 0.0), piece.length_m)
                cx, cy = piece.x_m + along * c, piece.y_m + along * s
            distance_sq = (px - cx) ** 2 + (py - cy) ** 2
            better = distance_sq < best_sq[rows]
            chosen = rows[better]
            best_sq[chosen] = distance_sq[better]
            best_s[chosen] = piece.s_start_m + along[better]
            best_index[chosen] = index
        self.s_robot_m, self._robot_piece = np.maximum(best_s, self.s_robot_m), best_index

    def _reach(self) -> tuple[Array, Array]:
        """Where each piece can lower the planned speed: from ``lo`` to ``hi`` of arc length. Beyond,
        its braking or accelerating curve is above the fastest cap, which no speed exceeds (each
        point is inside a piece, or at the end where the speed is 0), so skipping it is exact."""
        a, lag = self.limits.max_accel_mps2, self.limits.actuator_lag_s
        top = float(self._caps.max())
        if math.isinf(a) or not math.isfinite(top):
            return np.full(self._caps.shape, -math.inf), np.full(self._caps.shape, math.inf)
        excess = (top * top - self._caps * self._caps) / (2.0 * a)
        braking = (top - self._caps) * lag + excess
        margin = 1e-6 + 1e-6 * self.length_m
        return self._s_start - braking * 1.001 - margin, self._s_end + excess * 1.001 + margin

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

    def _closest_sample(self, index: int, px: Array, py: Array) -> IntArray:
        """The index of each point's closest sample of a corner: the first smallest squared
        distance, as :meth:`CornerPiece.closest_along_m`'s loop finds it. Searched in the three
        blocks about the nearest block centre; a point for which any other block could hold a
        sample as close (by its centre's distance less its radius) is searched in full."""
        xs, ys = self._corner_xy[index]  # type: ignore[misc]
        cx, cy, r = self._blocks(index)
        to_centre = np.hypot(cx[None, :] - px[:, None], cy[None, :] - py[:, None])
        nearest = np.argmin(to_centre, axis=1)
        first_block = np.maximum(nearest - 1, 0)
        window = np.minimum(first_block[:, None] * _BLOCK + np.arange(3 * _BLOCK), xs.size - 1)
        d_sq = (xs[window] - px[:, None]) ** 2 + (ys[window] - py[:, None]) ** 2
        pick = np.argmin(d_sq, axis=1)
        rows = np.arange(px.size)
        best, best_sq = window[rows, pick], d_sq[rows, pick]
        blocks = np.arange(cx.size)
        in_window = (blocks >= first_block[:, None]) & (blocks <= first_block[:, None] + 2)
        bound = np.where(in_window, np.inf, to_centre - r)
        unsure = np.flatnonzero(np.min(bound, axis=1) <= np.sqrt(best_sq) * (1.0 + 1e-9) + 1e-12)
        if unsure.size:
            full = (xs[None, :] - px[unsure, None]) ** 2 + (ys[None, :] - py[unsure, None]) ** 2
            best[unsure] = np.argmin(full, axis=1)
        return np.asarray(best, dtype=np.int64)

    def planned_speed(self, s_m: Array) -> Array:
        """:func:`service.tracking.speed_profile.planned_speed_mps` per candidate (the pieces that
        cannot lower it left out: see :meth:`_reach`)."""
        a, lag = self.limits.max_accel_mps2, self.limits.actuator_lag_s
        speed = _braking_speed(self.length_m - s_m, 0.0, a, lag)
        lo, hi = self._reach_lo, self._reach_hi
        near = np.flatnonzero((hi >= float(s_m.min())) & (lo <= float(s_m.max())))
        for j in near:
            s_start, s_end, cap = self._s_start[j], self._s_end[j], self._caps[j]
            behind = s_end <= s_m
            inside = ~behind & (s_start <= s_m)
            limit = np.where(behind, _accelerating_speed(s_m - s_end, cap, a),
                             np.where(inside, cap, _braking_speed(s_start - s_m, cap, a, lag)))
            speed = np.minimum(speed, limit)
        return np.maximum(speed, 0.0)

    def sample(self, k: int, t_s: float, dt_s: float, x_m: Array, y_m: Array) -> BatchDesired:
        length = self.length_m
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
        lead_factor = np.where(lead <= free, 1.0, np.where(lead >= most, 0.0, (most - lead) / (most - free)))
        target = (np.minimum(self.planned_speed(ahead_m), self.planned_speed(self.s_d_m))
                  * _start_ramp(t_s, self.tau_s) * lead_factor)
        if smoothing_s <= 0.0:
            self._v_r = target
        else:
            self._v_r = self._v_r + (target - self._v_r) * (1.0 - math.exp(-dt_s / smoothing_s))
        _, _, _, kappa = self._pose_kappa_at(np.minimum(self.s_d_m + self._v_r * self.kappa_ahead_s, length))
        x, y, th, _ = self._pose_kappa_at(self.s_d_m)
        return BatchDesired(x, y, th, self._v_r, self._v_r * kappa, self.s_d_m >= length)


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


def _accelerating_speed(distance_m: Array, v_start_mps: float, accel_mps2: float) -> Array:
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
    """Each candidate's distance to a polyline, searched within ``window_m`` of arc length about
    its last closest point (after a first global search), as :class:`PathTracker` does."""

    def __init__(self, path: Polyline, n: int, window_m: float = 3.0) -> None:
        self._ax = np.array([p[0] for p in path.points[:-1]])
        self._ay = np.array([p[1] for p in path.points[:-1]])
        self._ux = np.cos(np.array(path.headings_rad))
        self._uy = np.sin(np.array(path.headings_rad))
        self._len = np.array(path.lengths_m)
        self._start = np.array(path.starts_m)
        self.window_m = window_m
        self.s_m = np.zeros(n)
        self._first = True

    def take(self, rows: IntArray) -> None:
        self.s_m = self.s_m[rows]

    def _segment_of(self, s_m: Array) -> IntArray:
        return np.clip(np.searchsorted(self._start, s_m, side="right") - 1, 0, self._len.size - 1)

    def distance(self, x: Array, y: Array) -> Array:
        """The unsigned distance of each ``(x, y)`` to the path; moves each closest point on."""
        if self._first:
            first = np.zeros(x.shape, dtype=np.int64)
            last = np.full(x.shape, self._len.size - 1, dtype=np.int64)
            self._first = False
        else:
            first, last = self._segment_of(self.s_m - self.window_m), self._segment_of(self.s_m + self.window_m)
        lo, hi = int(first.min()), int(last.max()) + 1
        # All segments of the span at once, (N, S): the first smallest wins, as in the scalar loop.
        ax, ay, ux, uy = self._ax[lo:hi], self._ay[lo:hi], self._ux[lo:hi], self._uy[lo:hi]
        rel_x, rel_y = x[:, None] - ax, y[:, None] - ay
        along = np.minimum(np.maximum(rel_x * ux + rel_y * uy, 0.0), self._len[lo:hi])
        dx, dy = rel_x - along * ux, rel_y - along * uy
        distance_sq = dx * dx + dy * dy
        index = np.arange(lo, hi)
        outside = (index < first[:, None]) | (index > last[:, None])
        distance_sq[outside] = np.inf
        best = np.argmin(distance_sq, axis=1)
        rows = np.arange(x.size)
        best_sq = distance_sq[rows, best]
        best_s = self._start[lo + best] + along[rows, best]
        self.s_m = best_s
        return np.asarray(np.sqrt(best_sq), dtype=np.float64)
