"""A reference that respects the rover: the geometry and the speed the desired posture is given.

This is an extension of the paper, not the paper. Section V moves the desired point along the
polyline at ``v_r = v0 (1 - exp(-t/tau)) (1 - exp(-s/tau2))`` whatever the rover can do, and its
heading jumps at each corner: at speed the rover then swings past the corner and trails the
desired point. Equations (27)-(30) stay the control law; what they are given changes:

1. **The posture** (``P_d`` of (3), fed to (27)-(30)): each corner is replaced by a curve whose
   curvature ramps up linearly, holds, and ramps down (:func:`corner_piece`), the gentlest that
   passes within ``corner_tolerance_m`` of the corner, so ``theta_d`` turns continuously. A rover
   with a turning radius (a car) whose tightest curve passes farther than that first swings wide
   (:func:`counter_steer_rad`), as a driver does, to halve how far it cuts inside the corner.
2. **The desired speed** (``v_r`` of (27)-(28)): the largest speed at which the rover can stay
   on the smoothed path, from its limits: through a corner, its turn rate, wheel speed and
   actuator lag (:func:`corner_speed_mps`), the curvature ramps long enough for the angular
   acceleration (:func:`transition_length_m`); before a corner and before the goal, a braking
   curve that allows for the actuator's lag (:func:`braking_speed_mps`); after a corner, the
   acceleration limit (:func:`accelerating_speed_mps`); then a first-order smoothing
   (:func:`smoothed_speed_mps`) taken as far ahead as it delays, so the desired acceleration has
   no steps. The start ramp ``1 - exp(-t/tau)`` of III-A stays; the lag-aware braking curve
   replaces the stop ramp ``1 - exp(-s/tau2)``.
3. **The desired turn rate** (``w_d`` of (28)): ``w_d = v_r kappa``, ``kappa`` the curvature
   of the smoothed path the actuator's lag ahead of the desired point (0 on the straights, as
   in section V), so the turn is commanded when the rover has to start it.
4. **The desired point's progress**: its lead over the rover's closest point on the path is
   bounded (see :class:`service.tracking.paths.PlannedWaypointPath`).

Pure functions of numbers, one per step; the limits planned with are a margin below the rover's
own, so the controller keeps room for its corrections.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from service.tracking.geometry import Polyline
from service.tracking.limits import RoverLimits
from service.tracking.types import wrap_angle_rad


@dataclass(frozen=True, slots=True)
class ProfileLimits:
    """The limits the desired speed is planned with (SI; inf for none)."""

    max_speed_mps: float
    max_turn_rate_radps: float
    #: Largest wheel rim speed, m/s.
    max_wheel_rim_mps: float
    track_width_m: float
    max_accel_mps2: float
    max_ang_accel_radps2: float
    #: The actuator's lag: how long after a command the rover's speed follows it (first-order).
    actuator_lag_s: float = 0.0
    #: The farthest the smoothed path may pass from a corner.
    corner_tolerance_m: float = 0.05
    #: The desired speed and curvature pass a first-order lag of this time constant, so that
    #: the desired acceleration and turn rate have no steps (a bounded jerk); they are taken
    #: this much time ahead along the path, so the lag does not delay them.
    speed_smoothing_s: float = 0.2
    #: The largest curvature a corner's curve may have (a car's steering limit), 1/m; inf for none.
    max_curvature_radpm: float = math.inf

    @staticmethod
    def from_rover(limits: RoverLimits, v0_mps: float, actuator_lag_s: float, corner_tolerance_m: float,
                   margin: float = 0.8) -> ProfileLimits:
        """The rover's limits times ``margin`` (speed also capped at the cruise speed ``v0``; the
        curvature at ``margin`` over the minimum turning radius)."""
        radius = limits.min_turn_radius_m
        return ProfileLimits(
            max_speed_mps=min(v0_mps, limits.max_speed_mps),
            max_turn_rate_radps=margin * limits.max_turn_rate_radps,
            max_wheel_rim_mps=margin * limits.max_wheel_speed_radps * limits.wheel_radius_m,
            track_width_m=limits.track_width_m,
            max_accel_mps2=margin * limits.max_accel_mps2,
            max_ang_accel_radps2=margin * limits.max_ang_accel_radps2,
            actuator_lag_s=actuator_lag_s, corner_tolerance_m=corner_tolerance_m,
            max_curvature_radpm=margin / radius if radius > 0.0 else math.inf)


# --- 1. the posture: corners become arcs -------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Piece:
    """A straight (``kappa = 0``) or an arc of the smoothed path, by where it starts."""

    s_start_m: float
    length_m: float
    x_m: float
    y_m: float
    heading_rad: float
    #: Signed curvature d(theta)/ds, 1/m: positive turns clockwise (right) in NED.
    kappa_radpm: float

    @property
    def s_end_m(self) -> float:
        return self.s_start_m + self.length_m

    def pose_at(self, along_m: float) -> tuple[float, float, float]:
        """``(x, y, theta)`` at ``along_m`` from this piece's start."""
        theta0, k = self.heading_rad, self.kappa_radpm
        if k == 0.0:
            return self.x_m + along_m * math.cos(theta0), self.y_m + along_m * math.sin(theta0), theta0
        theta = theta0 + k * along_m
        # Centre at p0 + (1/k)(-sin theta0, cos theta0); the point at (1/k)(sin theta, -cos theta) from it.
        return (self.x_m + (math.sin(theta) - math.sin(theta0)) / k,
                self.y_m + (math.cos(theta0) - math.cos(theta)) / k, theta)

    def closest_along_m(self, x_m: float, y_m: float) -> float:
        """Where on this piece the point ``(x, y)`` is closest (clamped to the piece)."""
        theta0, k = self.heading_rad, self.kappa_radpm
        if k == 0.0:
            along = (x_m - self.x_m) * math.cos(theta0) + (y_m - self.y_m) * math.sin(theta0)
        else:
            cx, cy = self.x_m - math.sin(theta0) / k, self.y_m + math.cos(theta0) / k
            phi = math.atan2(y_m - cy, x_m - cx)
            theta = phi + math.pi / 2.0 if k > 0.0 else phi - math.pi / 2.0
            sweep = wrap_angle_rad(theta - theta0)
            along = sweep / k
            if along < -0.5 * self.length_m:  # wrapped the wrong way round a short arc
                along += 2.0 * math.pi / abs(k)
        return min(max(along, 0.0), self.length_m)


@dataclass(frozen=True, slots=True)
class CornerPiece:
    """A corner turned along a curve whose curvature ramps linearly up to ``kappa_peak``, holds,
    and ramps down (clothoid transitions around a circular arc), so that ``w_d = v kappa`` rises
    no faster than the angular acceleration allows. Sampled every ``ds_m`` from its start."""

    s_start_m: float
    length_m: float
    xs: tuple[float, ...]
    ys: tuple[float, ...]
    thetas: tuple[float, ...]
    kappas: tuple[float, ...]
    ds_m: float
    #: The largest curvature along it (signed like the turn).
    kappa_radpm: float

    @property
    def s_end_m(self) -> float:
        return self.s_start_m + self.length_m

    def _index(self, along_m: float) -> tuple[int, float]:
        position = min(max(along_m, 0.0), self.length_m) / self.ds_m
        index = min(int(position), len(self.xs) - 2)
        return index, position - index

    def pose_at(self, along_m: float) -> tuple[float, float, float]:
        i, f = self._index(along_m)
        return (self.xs[i] + f * (self.xs[i + 1] - self.xs[i]), self.ys[i] + f * (self.ys[i + 1] - self.ys[i]),
                self.thetas[i] + f * (self.thetas[i + 1] - self.thetas[i]))

    def kappa_at(self, along_m: float) -> float:
        i, f = self._index(along_m)
        return self.kappas[i] + f * (self.kappas[i + 1] - self.kappas[i])

    def closest_along_m(self, x_m: float, y_m: float) -> float:
        best, best_sq = 0, math.inf
        for i, (px, py) in enumerate(zip(self.xs, self.ys, strict=True)):
            d_sq = (px - x_m) ** 2 + (py - y_m) ** 2
            if d_sq < best_sq:
                best, best_sq = i, d_sq
        return best * self.ds_m


def corner_curvature(s_m: float, kappa_peak: float, transition_m: float, arc_m: float) -> float:
    """The curvature ``s_m`` into a corner: a linear ramp over ``transition_m``, ``arc_m`` at the
    peak, a linear ramp down."""
    if transition_m > 0.0 and s_m < transition_m:
        return kappa_peak * s_m / transition_m
    if s_m <= transition_m + arc_m:
        return kappa_peak
    return kappa_peak * max(1.0 - (s_m - transition_m - arc_m) / transition_m, 0.0) if transition_m > 0.0 else 0.0


#: A corner's curve sampled from its entry: ``xs, ys, thetas, kappas`` and the step ``ds``.
CurveSamples = tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64],
                     npt.NDArray[np.float64], float]


def _corner_curve(turn_rad: float, kappa_peak: float, transition_m: float, samples: int) -> CurveSamples:
    """:func:`integrate_corner` over numpy arrays: the same sums, in the same order."""
    turn = abs(turn_rad)
    transition_m = min(transition_m, turn / kappa_peak)
    arc_m = turn / kappa_peak - transition_m
    ds = (2.0 * transition_m + arc_m) / samples
    sign = 1.0 if turn_rad > 0.0 else -1.0

    def curvature(s_m: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:  # corner_curvature, elementwise
        if transition_m <= 0.0:
            return np.where(s_m <= arc_m, kappa_peak, 0.0)
        down = kappa_peak * np.maximum(1.0 - (s_m - transition_m - arc_m) / transition_m, 0.0)
        return np.where(s_m < transition_m, kappa_peak * s_m / transition_m,
                        np.where(s_m <= transition_m + arc_m, kappa_peak, down))

    return _integrate_curvature(curvature, sign, ds, samples)


def _integrate_curvature(curvature: Callable[[npt.NDArray[np.float64]], npt.NDArray[np.float64]], sign: float,
                         ds: float, samples: int) -> CurveSamples:
    """The curve from the origin at heading 0 whose curvature ``s`` along it is ``sign curvature(s)``
    (0 at its start): ``xs, ys, thetas, kappas`` every ``ds``, and ``ds``; the heading summed step
    by step, the position at each step's mid-heading."""
    k = np.arange(1, samples + 1, dtype=np.float64)
    k_mid = sign * curvature((k - 0.5) * ds)
    thetas = np.concatenate(([0.0], np.cumsum(k_mid * ds)))
    theta_mid = thetas[:-1] + 0.5 * k_mid * ds
    xs = np.concatenate(([0.0], np.cumsum(ds * np.cos(theta_mid))))
    ys = np.concatenate(([0.0], np.cumsum(ds * np.sin(theta_mid))))
    kappas = np.concatenate(([0.0], sign * curvature(k * ds)))
    return xs, ys, thetas, kappas, ds


def counter_steer_knots(turn_rad: float, kappa_peak: float, transition_m: float,
                        counter_rad: float) -> tuple[list[float], list[float]]:
    """A counter-steered corner's curvature, positive towards the turn, as ``(s, kappa)`` knots
    joined by straight lines: it turns away by ``counter_rad``, towards the turn by
    ``|turn| + 2 counter_rad``, away by ``counter_rad`` again, every level at most ``kappa_peak``
    and every change at the slope ``kappa_peak / transition_m`` of a plain corner's ramps (so it
    asks no more angular acceleration). A turn too small to reach a level peaks lower (a
    triangle of the same area). Symmetric in ``s``: the curve is its own mirror image about the
    corner's bisector. With ``counter_rad = 0``, for a turn that reaches the peak, it is
    :func:`corner_curvature`'s corner."""
    slope = kappa_peak / transition_m
    away = min(kappa_peak, math.sqrt(counter_rad * slope))  # its area: away^2 / slope (+ away hold)
    hold_away = (counter_rad - away * away / slope) / away if away == kappa_peak else 0.0
    towards_area = abs(turn_rad) + 2.0 * counter_rad
    towards = min(kappa_peak, math.sqrt(towards_area * slope))
    hold_towards = max(towards_area - towards * towards / slope, 0.0) / towards
    s, kappa = [0.0], [0.0]
    for length, level in ([(away / slope, -away), (hold_away, -away)] if away > 0.0 else []) + [
            ((away + towards) / slope, towards), (hold_towards, towards), ((away + towards) / slope, -away)] + (
            [(hold_away, -away), (away / slope, 0.0)] if away > 0.0 else []):
        s.append(s[-1] + length)
        kappa.append(level)
    return s, kappa


def counter_steered_curve(turn_rad: float, kappa_peak: float, transition_m: float, counter_rad: float,
                          ds_max_m: float, samples_min: int = 200) -> CurveSamples:
    """:func:`counter_steer_knots`' curve from its entry (origin, heading 0), as
    :func:`_integrate_curvature` gives it: at least ``samples_min`` steps of at most ``ds_max_m``,
    and at most 5000."""
    knots_s, knots_kappa = counter_steer_knots(turn_rad, kappa_peak, transition_m, counter_rad)
    length = knots_s[-1]
    samples = min(max(samples_min, int(length / ds_max_m) + 1), 5000)

    def curvature(s_m: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        return np.interp(s_m, knots_s, knots_kappa)

    return _integrate_curvature(curvature, 1.0 if turn_rad > 0.0 else -1.0, length / samples, samples)


def corner_cross_track_m(turn_rad: float, xs: npt.NDArray[np.float64], ys: npt.NDArray[np.float64]) -> tuple[float,
                                                                                                            float]:
    """``(T, cross-track)``: how far before the vertex a corner's curve (from the origin along
    ``y = 0``, ending on the outgoing leg) starts, and the farthest it passes from the two legs
    (each point's distance to the nearer leg, as the cross-track against the polyline)."""
    vx = float(xs[-1] - ys[-1] / math.tan(turn_rad))
    dx = xs - vx
    to_vertex = np.hypot(dx, ys)
    incoming = np.where(dx <= 0.0, np.abs(ys), to_vertex)
    c, s = math.cos(turn_rad), math.sin(turn_rad)
    outgoing = np.where(dx * c + ys * s >= 0.0, np.abs(ys * c - dx * s), to_vertex)
    return vx, float(np.max(np.minimum(incoming, outgoing)))


#: The golden ratio's conjugate, ``(sqrt 5 - 1) / 2``: how a golden-section search shrinks its bracket.
GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


def counter_steer_rad(turn_rad: float, kappa_peak: float, room_m: float, limits: ProfileLimits) -> float:
    """How far a corner turned at the curvature limit ``kappa_peak`` first turns away from it.

    0 where its plain curve passes within ``corner_tolerance_m`` of the vertex, or needs more than
    the ``room_m`` before it. Otherwise the angle, within ``[0, 90 deg]`` and the room, that
    passes nearest the two legs (:func:`corner_cross_track_m`): swinging wide first moves the
    curve outwards, so it cuts less inside and swings more outside (for a 90-degree corner at the
    car's limit, half the plain curve's cut at about 13 degrees). Golden-section search on that
    cross-track, which falls and then rises with the angle, to within 2e-5 rad; a curve that
    starts before the room counts as infinitely far (the start moves back as the angle grows)."""
    transition = transition_length_m(kappa_peak, corner_speed_mps(kappa_peak, limits), limits)
    start_m, deviation = corner_fit_of(turn_rad, kappa_peak, transition, 200)
    if deviation <= limits.corner_tolerance_m or start_m > room_m:
        return 0.0

    def cross_track_m(counter_rad: float) -> float:
        xs, ys, _, _, _ = counter_steered_curve(turn_rad, kappa_peak, transition, counter_rad, math.inf)
        start_m, worst_m = corner_cross_track_m(turn_rad, xs, ys)
        return worst_m if start_m <= room_m else math.inf

    lo, hi = 0.0, math.pi / 2.0
    a, b = (1.0 - GOLDEN) * hi, GOLDEN * hi
    fa, fb = cross_track_m(a), cross_track_m(b)
    for _ in range(24):
        if fa <= fb:
            hi, b, fb = b, a, fa
            a = hi - GOLDEN * (hi - lo)
            fa = cross_track_m(a)
        else:
            lo, a, fa = a, b, fb
            b = lo + GOLDEN * (hi - lo)
            fb = cross_track_m(b)
    return lo  # 0, or an angle whose curve fits the room (a wider one that does not is never kept)


def integrate_corner(turn_rad: float, kappa_peak: float, transition_m: float,
                     samples: int) -> tuple[list[float], list[float], list[float], list[float], float]:
    """The corner's curve from its entry (origin, heading 0): ``xs, ys, thetas, kappas`` every
    ``ds``, and ``ds``. The ramps each turn by ``kappa transition / 2``, the arc by the rest; the
    heading is summed step by step, the position at each step's mid-heading."""
    xs, ys, thetas, kappas, ds = _corner_curve(turn_rad, kappa_peak, transition_m, samples)
    return xs.tolist(), ys.tolist(), thetas.tolist(), kappas.tolist(), ds


def corner_fit(turn_rad: float, xs: list[float], ys: list[float]) -> tuple[float, float]:
    """``(T, deviation)``: how far before the vertex the corner's curve starts (the legs meet at
    the vertex), and the farthest it passes from the vertex (at its middle, by symmetry)."""
    ex, ey = xs[-1], ys[-1]
    # The outgoing leg through the curve's end meets the incoming one (y = 0) at the vertex.
    vx = ex - ey / math.tan(turn_rad)
    deviation = min(math.hypot(x - vx, y) for x, y in zip(xs, ys, strict=True))
    return vx, deviation


def corner_fit_of(turn_rad: float, kappa_peak: float, transition_m: float, samples: int) -> tuple[float, float]:
    """:func:`corner_fit` of :func:`integrate_corner`'s curve, on its arrays (a corner's search
    evaluates dozens of curves: in pure Python that cost about 5 ms a corner)."""
    xs, ys, _, _, _ = _corner_curve(turn_rad, kappa_peak, transition_m, samples)
    vx = float(xs[-1] - ys[-1] / math.tan(turn_rad))
    return vx, float(np.min(np.hypot(xs - vx, ys)))


def corner_speed_mps(kappa_peak: float, limits: ProfileLimits) -> float:
    """The speed through a corner of peak curvature ``kappa``: :func:`turn_speed_limit_mps`
    without the ramp-up term (the transitions give the turn rate its time)."""
    return turn_speed_limit_mps(kappa_peak, limits, ramp=False)


def ramp_speed_limit_mps(piece: CornerPiece, limits: ProfileLimits) -> float:
    """The speed at which the turn rate ``w = v kappa`` of a corner's curve rises and falls no faster
    than the planned angular acceleration: ``dw/dt = v^2 dkappa/ds <= alpha``, so
    ``v <= sqrt(alpha / max |dkappa/ds|)``. For a corner whose ramps have the length
    :func:`transition_length_m` asks, this is the speed they were made for; a small turn has
    shorter ramps (the curvature turns back before its peak would need them), and a slower speed."""
    if math.isinf(limits.max_ang_accel_radps2):
        return math.inf
    steepest = max(abs(b - a) for a, b in itertools.pairwise(piece.kappas)) / piece.ds_m
    return math.sqrt(limits.max_ang_accel_radps2 / steepest) if steepest > 0.0 else math.inf


def piece_speed_cap_mps(piece: Piece | CornerPiece, limits: ProfileLimits) -> float:
    """The fastest along a piece: :func:`corner_speed_mps` of its peak curvature, and for a
    corner's curve also :func:`ramp_speed_limit_mps`."""
    cap = corner_speed_mps(piece.kappa_radpm, limits)
    return min(cap, ramp_speed_limit_mps(piece, limits)) if isinstance(piece, CornerPiece) else cap


def transition_length_m(kappa_peak: float, speed_mps: float, limits: ProfileLimits) -> float:
    """The ramp length over which ``w = v kappa`` rises at the planned angular acceleration:
    ``v^2 kappa / alpha`` (at least a centimetre)."""
    if math.isinf(limits.max_ang_accel_radps2):
        return 0.01
    return max(speed_mps * speed_mps * kappa_peak / limits.max_ang_accel_radps2, 0.01)


#: A planned corner: ``kappa_peak, T, speed, xs, ys, thetas, kappas, ds`` (see :func:`corner_piece`).
PlannedCorner = tuple[float, float, float, list[float], list[float], list[float], list[float], float]


def corner_piece(turn_rad: float, room_m: float, limits: ProfileLimits) -> PlannedCorner:
    """The gentlest corner curve (the smallest peak curvature, so the fastest) that passes within
    ``corner_tolerance_m`` of the vertex and starts no more than ``room_m`` before it. Bisection
    on the peak curvature: both the deviation and the room taken shrink as it grows. The peak is
    at most ``max_curvature_radpm``: a rover that cannot turn tighter passes farther from the
    vertex than the tolerance (:func:`smoothed_pieces` then swings it wide,
    :func:`wide_corner_piece`, to pass as near the two legs as its curvature lets it).
    Returns ``kappa_peak, T, speed, xs, ys, thetas, kappas, ds``."""
    def fit(kappa: float, samples: int) -> tuple[float, float, float, tuple[list[float], list[float], list[float],
                                                                              list[float], float]]:
        speed = corner_speed_mps(kappa, limits)
        curve = integrate_corner(turn_rad, kappa, transition_length_m(kappa, speed, limits), samples)
        T, deviation = corner_fit(turn_rad, curve[0], curve[1])
        return T, deviation, speed, curve

    lo, hi = math.log(abs(turn_rad) / (4.0 * max(room_m, 1e-3))), math.log(min(1e3, limits.max_curvature_radpm))
    lo = min(lo, hi)
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        kappa = math.exp(mid)
        T, deviation = corner_fit_of(turn_rad, kappa, transition_length_m(kappa, corner_speed_mps(kappa, limits),
                                                                           limits), corner_samples(turn_rad, kappa))
        if deviation <= limits.corner_tolerance_m and room_m >= T:
            hi = mid
        else:
            lo = mid
    kappa = math.exp(hi)
    T, _, speed, (xs, ys, thetas, kappas, ds) = fit(kappa, corner_samples(turn_rad, kappa))
    return kappa, T, speed, xs, ys, thetas, kappas, ds


def corner_samples(turn_rad: float, kappa_peak: float) -> int:
    """How many steps a corner's curve is sampled in: every 5 mm of its arc, at least 200, at most 5000.
    The bisection of :func:`corner_piece` fits each candidate in as many as its final curve has: a small
    turn's start ``T`` moves by its sampling (it is the outgoing leg's crossing of the incoming one, at a
    shallow angle), and a curve fitted in 200 steps began up to 5 mm before the room it was given when
    drawn in 800: two such corners on a leg then overlapped, and a path with 1-degree kinks was refused."""
    return min(max(200, int(abs(turn_rad) / kappa_peak / 0.005) + 1), 5000)


def wide_corner_piece(turn_rad: float, kappa_peak: float, room_m: float,
                      limits: ProfileLimits) -> PlannedCorner | None:
    """A corner at the curvature limit ``kappa_peak`` swung wide (:func:`counter_steer_rad`)
    within ``room_m``, as :func:`corner_piece` returns a corner; None where it need not or cannot."""
    counter = counter_steer_rad(turn_rad, kappa_peak, room_m, limits)
    if counter == 0.0:
        return None
    speed = corner_speed_mps(kappa_peak, limits)
    xs, ys, thetas, kappas, ds = counter_steered_curve(turn_rad, kappa_peak,
                                                       transition_length_m(kappa_peak, speed, limits), counter, 0.005)
    start_m, _ = corner_cross_track_m(turn_rad, xs, ys)
    return kappa_peak, start_m, speed, xs.tolist(), ys.tolist(), thetas.tolist(), kappas.tolist(), ds


PathPiece = Piece | CornerPiece


def smoothed_pieces(polyline: Polyline, limits: ProfileLimits) -> list[PathPiece]:
    """The polyline with each corner replaced by its curve (:func:`corner_piece`); an inner leg
    is shared between its two corners, the first and last legs belong to their one corner; a
    corner at the curvature limit then takes what its neighbours leave."""
    points, headings, lengths = polyline.points, polyline.headings_rad, polyline.lengths_m
    n_legs = len(lengths)
    turns = [wrap_angle_rad(headings[i] - headings[i - 1]) for i in range(1, n_legs)]
    corners: list[PlannedCorner | None] = []
    for i, turn in enumerate(turns, start=1):
        room_in = lengths[i - 1] * (1.0 if i == 1 else 0.5)
        room_out = lengths[i] * (1.0 if i == n_legs - 1 else 0.5)
        corners.append(corner_piece(turn, min(room_in, room_out) * 0.999, limits) if abs(turn) > 1e-6 else None)
    tangents = [0.0 if c is None else c[1] for c in corners]
    # A corner at the curvature limit swings wide, and may want more than half a shared leg for it:
    # each in turn takes what its neighbours leave of the legs it shares (their starts as they stand).
    for index, corner in enumerate(corners):
        if corner is None or corner[0] < limits.max_curvature_radpm * (1.0 - 1e-9):
            continue
        before = tangents[index - 1] if index > 0 else 0.0
        after = tangents[index + 1] if index + 1 < len(corners) else 0.0
        room = min(lengths[index] - before, lengths[index + 1] - after) * 0.999
        wide = wide_corner_piece(turns[index], corner[0], room, limits)
        if wide is not None:
            corners[index], tangents[index] = wide, wide[1]
    for leg in range(n_legs):
        refuse_overlapping_corners(polyline, turns, tangents, leg, limits)
    pieces: list[PathPiece] = []
    s = 0.0
    for leg in range(n_legs):
        cut_start = tangents[leg - 1] if leg > 0 else 0.0
        cut_end = tangents[leg] if leg < n_legs - 1 else 0.0
        (ax, ay), heading = points[leg], headings[leg]
        length = max(lengths[leg] - cut_start - cut_end, 0.0)
        if length > 1e-6:
            pieces.append(Piece(s, length, ax + cut_start * math.cos(heading), ay + cut_start * math.sin(heading),
                                heading, 0.0))
            s += length
        corner = corners[leg] if leg < n_legs - 1 else None
        if corner is not None:
            kappa, T, _, xs, ys, thetas, kappas, ds = corner
            bx, by = points[leg + 1]
            ox, oy = bx - T * math.cos(heading), by - T * math.sin(heading)
            c, si = math.cos(heading), math.sin(heading)
            gx = tuple(ox + c * x - si * y for x, y in zip(xs, ys, strict=True))
            gy = tuple(oy + si * x + c * y for x, y in zip(xs, ys, strict=True))
            length_c = ds * (len(xs) - 1)
            pieces.append(CornerPiece(s, length_c, gx, gy, tuple(heading + t for t in thetas), tuple(kappas), ds,
                                      math.copysign(kappa, turns[leg])))
            s += length_c
    return pieces


def refuse_overlapping_corners(polyline: Polyline, turns: Sequence[float], tangents: Sequence[float], leg: int,
                               limits: ProfileLimits) -> None:
    """Raise ValueError where the curves of the corners at the ends of leg ``leg`` need more of it
    than it has. On an inner leg only a rover with a turning radius gets here (a corner's curve
    otherwise shrinks into its half of the leg): at its tightest turn the second curve would begin
    behind the end of the first, and the planned posture would jump back along the leg by the
    overlap. On the first or the last leg the one corner's curve would begin before the path's start
    (or end past its end), the plan starting away from the rover: a car's sharp corner on a short end
    leg, or a turn straight back along the leg it came on (no curve ends on such an outgoing leg: the
    fit's start is some 1e13 m off, or NaN, and the daemon took the path for finished at once)."""
    before_m = tangents[leg - 1] if leg > 0 else 0.0
    after_m = tangents[leg] if leg < len(tangents) else 0.0
    need_m, length_m = before_m + after_m, polyline.lengths_m[leg]
    if need_m <= length_m + 1e-6:  # also False for a NaN fit: refused
        return
    (ax, ay), (bx, by) = polyline.points[leg], polyline.points[leg + 1]
    ends = [(turns[leg - 1], ax, ay)] if leg > 0 else []
    ends += [(turns[leg], bx, by)] if leg < len(turns) else []
    for turn, x, y in ends:
        if abs(turn) >= math.pi - 1e-6:
            raise ValueError(
                f"the path turns straight back at ({x:.2f}, {y:.2f}) m ({math.degrees(turn):+.0f} deg): no corner "
                "curve ends on the line it came along; offset the way back (two corners) or use profile 'paper'")
    tightest = (f"this rover's tightest planned turn (radius {1.0 / limits.max_curvature_radpm:.2f} m, from "
                "rover.min_turn_radius_m)" if math.isfinite(limits.max_curvature_radpm) else "the sharpest curve "
                "this rover's limits allow")
    turns_named = " and ".join(f"{math.degrees(turn):+.0f}" for turn, _, _ in ends)
    which = "the turns at its ends" if len(ends) == 2 else ("the turn at its start" if leg > 0 else
                                                            "the turn at its end")
    raise ValueError(
        f"the leg from ({ax:.2f}, {ay:.2f}) to ({bx:.2f}, {by:.2f}) m is {length_m:.2f} m long, but {which} "
        f"({turns_named} deg) {'need' if len(ends) == 2 else 'needs'} {need_m:.2f} m of it at {tightest}: lengthen the "
        f"leg by {need_m - length_m:.2f} m or soften a turn")


# --- 2. the desired speed -----------------------------------------------------------------------


def turn_speed_limit_mps(kappa_radpm: float, limits: ProfileLimits, ramp: bool = True) -> float:
    """The largest speed along a curvature ``kappa`` the rover can keep to:

    - its turn rate: ``v |kappa| <= w_max``;
    - its faster wheel (25)-(26): ``v (1 + D_w |kappa| / 2) <= rim speed``;
    - the turn rate ``v |kappa|`` has to build up, at ``alpha`` after the actuator's lag ``T``:
      meanwhile the rover runs on straight for about ``v (T + v |kappa| / (2 alpha))``; keep that
      within half the arc's radius: ``(|kappa|/(2 alpha)) v^2 + T v <= 1 / (2 |kappa|)``.
    """
    k = abs(kappa_radpm)
    speed = limits.max_speed_mps
    if k == 0.0:
        return speed
    speed = min(speed, limits.max_turn_rate_radps / k,
                limits.max_wheel_rim_mps / (1.0 + 0.5 * limits.track_width_m * k))
    a = k / (2.0 * limits.max_ang_accel_radps2) if ramp and math.isfinite(limits.max_ang_accel_radps2) else 0.0
    b, c = limits.actuator_lag_s, 0.5 / k
    if a > 0.0:
        speed = min(speed, (-b + math.sqrt(b * b + 4.0 * a * c)) / (2.0 * a))
    elif b > 0.0:
        speed = min(speed, c / b)
    return speed


def braking_speed_mps(distance_m: float, v_end_mps: float, accel_mps2: float, lag_s: float) -> float:
    """The largest speed from which the rover is down to ``v_end`` within ``distance_m``,
    braking at ``accel`` after its actuator's lag ``T`` (during which it keeps the excess
    ``v - v_end``): ``(v - v_end) T + (v^2 - v_end^2) / (2 a) <= d``, so
    ``v = -a T + sqrt(a^2 T^2 + 2 a (d + v_end T) + v_end^2)``, which is ``v_end`` at ``d = 0``."""
    d = max(distance_m, 0.0)
    if math.isinf(accel_mps2):
        return math.inf if lag_s == 0.0 else v_end_mps + d / lag_s
    aT = accel_mps2 * lag_s
    return -aT + math.sqrt(aT * aT + 2.0 * accel_mps2 * (d + v_end_mps * lag_s) + v_end_mps * v_end_mps)


def accelerating_speed_mps(distance_m: float, v_start_mps: float, accel_mps2: float) -> float:
    """The fastest the rover can be ``distance_m`` after a point it passed at ``v_start``:
    ``sqrt(v_start^2 + 2 a d)``."""
    if math.isinf(accel_mps2):
        return math.inf
    return math.sqrt(v_start_mps * v_start_mps + 2.0 * accel_mps2 * max(distance_m, 0.0))


def planned_speed_mps(s_m: float, pieces: Sequence[PathPiece], caps_mps: Sequence[float], length_m: float,
                      limits: ProfileLimits) -> float:
    """The desired speed at arc length ``s_m``: its own piece's cap, the braking curve to every
    slower piece ahead and to the stop at ``length_m``, the acceleration from every slower
    piece behind."""
    a, lag = limits.max_accel_mps2, limits.actuator_lag_s
    speed = braking_speed_mps(length_m - s_m, 0.0, a, lag)
    for piece, cap in zip(pieces, caps_mps, strict=True):
        if piece.s_end_m <= s_m:
            speed = min(speed, accelerating_speed_mps(s_m - piece.s_end_m, cap, a))
        elif piece.s_start_m <= s_m:
            speed = min(speed, cap)
        else:
            speed = min(speed, braking_speed_mps(piece.s_start_m - s_m, cap, a, lag))
    return max(speed, 0.0)


def influence_m(cap_mps: float, limits: ProfileLimits) -> float:
    """How far from a piece of speed cap ``cap`` the planned speed can still be below the top speed
    because of it: before it, the braking distance from the top speed down to ``cap``
    (:func:`braking_speed_mps`); after it, the distance to accelerate back (shorter). Beyond this a
    piece's curve is above the top speed and cannot lower the minimum of
    :func:`planned_speed_mps`, so only the pieces within it need to be looked at."""
    v_max, a = limits.max_speed_mps, limits.max_accel_mps2
    excess = max(v_max - cap_mps, 0.0)
    return excess * limits.actuator_lag_s + (0.0 if math.isinf(a) else (v_max * v_max - cap_mps * cap_mps) / (2.0 * a))


def smoothed_speed_mps(previous_mps: float, target_mps: float, dt_s: float, smoothing_s: float) -> float:
    """One exact step of the first-order lag on the desired speed: toward ``target`` by
    ``1 - exp(-dt / smoothing)`` of the way."""
    if smoothing_s <= 0.0:
        return target_mps
    return previous_mps + (target_mps - previous_mps) * (1.0 - math.exp(-dt_s / smoothing_s))


# --- 4. the desired point's lead ----------------------------------------------------------------


def lead_factor(lead_m: float, free_lead_m: float, max_lead_m: float) -> float:
    """How much of the planned speed the desired point takes: all of it while it leads the
    rover's closest point by up to ``free_lead_m``, none at ``max_lead_m``, linear between."""
    if lead_m <= free_lead_m:
        return 1.0
    if lead_m >= max_lead_m:
        return 0.0
    return (max_lead_m - lead_m) / (max_lead_m - free_lead_m)
