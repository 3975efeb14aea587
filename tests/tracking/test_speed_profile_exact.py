"""The speed profile against closed forms: each speed limit, the braking and accelerating
curves, the lead bound, the corner's curve (arcs, ramps, its fit to the vertex) and the
planned speed along a path of pieces.
"""

from __future__ import annotations

import itertools
import math

import pytest

from service.tracking.geometry import Polyline
from service.tracking.limits import RoverLimits
from service.tracking.speed_profile import (
    CornerPiece,
    Piece,
    ProfileLimits,
    accelerating_speed_mps,
    braking_speed_mps,
    corner_curvature,
    corner_fit,
    corner_piece,
    corner_speed_mps,
    influence_m,
    integrate_corner,
    lead_factor,
    planned_speed_mps,
    smoothed_pieces,
    smoothed_speed_mps,
    transition_length_m,
    turn_speed_limit_mps,
)
from service.tracking.types import wrap_angle_rad

#: Speed 1, turn rate 5, rim 1.2 on a 0.4 m track, 0.5 m/s^2, 2 rad/s^2, a 0.1 s lag.
LIMITS = ProfileLimits(max_speed_mps=1.0, max_turn_rate_radps=5.0, max_wheel_rim_mps=1.2, track_width_m=0.4,
                       max_accel_mps2=0.5, max_ang_accel_radps2=2.0, actuator_lag_s=0.1)
INF = math.inf


def limits(**changes: float) -> ProfileLimits:
    fields = {"max_speed_mps": 1.0, "max_turn_rate_radps": 5.0, "max_wheel_rim_mps": 1.2, "track_width_m": 0.4,
              "max_accel_mps2": 0.5, "max_ang_accel_radps2": 2.0, "actuator_lag_s": 0.1}
    fields.update(changes)
    return ProfileLimits(**fields)


def test_profile_limits_from_the_rover_are_a_margin_below_it() -> None:
    rover = RoverLimits(max_speed_mps=1.5, max_turn_rate_radps=2.0, max_wheel_speed_radps=10.0, max_accel_mps2=1.0,
                        max_ang_accel_radps2=4.0, wheel_radius_m=0.1, track_width_m=0.5)
    p = ProfileLimits.from_rover(rover, v0_mps=0.8, actuator_lag_s=0.15, corner_tolerance_m=0.07)
    assert p.max_speed_mps == 0.8  # the cruise speed, below the rover's 1.5
    assert p.max_turn_rate_radps == pytest.approx(1.6)
    assert p.max_wheel_rim_mps == pytest.approx(0.8)
    assert p.track_width_m == 0.5
    assert p.max_accel_mps2 == pytest.approx(0.8)
    assert p.max_ang_accel_radps2 == pytest.approx(3.2)
    assert (p.actuator_lag_s, p.corner_tolerance_m, p.speed_smoothing_s) == (0.15, 0.07, 0.2)
    assert ProfileLimits.from_rover(rover, 2.0, 0.0, 0.05, margin=0.5).max_speed_mps == 1.5
    assert ProfileLimits.from_rover(rover, 2.0, 0.0, 0.05, margin=0.5).max_turn_rate_radps == 1.0
    assert LIMITS.corner_tolerance_m == 0.05


def test_a_straight_allows_the_top_speed() -> None:
    assert turn_speed_limit_mps(0.0, LIMITS) == 1.0


def test_each_limit_of_the_turn_speed() -> None:
    # kappa = 2: turn rate 5 / 2 = 2.5; wheel 1.2 / (1 + 0.2 * 2) = 0.857; the ramp
    # 0.5 v^2 + 0.1 v = 0.25 gives v = (-0.1 + sqrt(0.01 + 0.5)) / 1 = 0.614.
    ramp = -0.1 + math.sqrt(0.01 + 0.5)
    assert 0.5 * ramp ** 2 + 0.1 * ramp == pytest.approx(0.25)
    assert turn_speed_limit_mps(2.0, LIMITS) == pytest.approx(ramp)
    assert turn_speed_limit_mps(-2.0, LIMITS) == pytest.approx(ramp)
    # Without the ramp term: the lag alone allows c / b = 0.25 / 0.1 = 2.5; the wheel binds.
    assert turn_speed_limit_mps(2.0, LIMITS, ramp=False) == pytest.approx(1.2 / 1.4)
    assert corner_speed_mps(2.0, LIMITS) == pytest.approx(1.2 / 1.4)
    # The turn rate binds when it is the smallest.
    assert turn_speed_limit_mps(2.0, limits(max_turn_rate_radps=1.0)) == pytest.approx(0.5)
    # The top speed binds on a gentle curve.
    assert turn_speed_limit_mps(0.1, LIMITS) == 1.0
    # The lag alone (no ramp, no other limit): 1 / (2 kappa T).
    free = limits(max_turn_rate_radps=INF, max_wheel_rim_mps=INF, max_speed_mps=INF, max_ang_accel_radps2=INF)
    assert turn_speed_limit_mps(2.0, free) == pytest.approx(0.25 / 0.1)
    assert turn_speed_limit_mps(2.0, free, ramp=False) == pytest.approx(2.5)
    # No lag and no angular acceleration limit: nothing but the rest.
    assert turn_speed_limit_mps(2.0, limits(max_ang_accel_radps2=INF, actuator_lag_s=0.0)) == pytest.approx(1.2 / 1.4)
    # The ramp without lag: a v^2 = c, v = sqrt(0.25 / 0.5).
    no_lag = limits(max_turn_rate_radps=INF, max_wheel_rim_mps=INF, max_speed_mps=INF, actuator_lag_s=0.0)
    assert turn_speed_limit_mps(2.0, no_lag) == pytest.approx(math.sqrt(0.5))
    assert turn_speed_limit_mps(2.0, no_lag, ramp=False) == INF


def test_braking_speed_stops_within_the_distance_after_the_lag() -> None:
    # d = 1, to rest, a = 0.5, T = 0.1: v = -0.05 + sqrt(0.0025 + 1.0); check v T + v^2 / (2 a) = d.
    v = braking_speed_mps(1.0, 0.0, 0.5, 0.1)
    assert v == pytest.approx(-0.05 + math.sqrt(1.0025))
    assert v * 0.1 + v * v / 1.0 == pytest.approx(1.0)
    # Down to 0.2 m/s: (v - 0.2) T + (v^2 - 0.04) / (2 a) = d.
    v = braking_speed_mps(1.0, 0.2, 0.5, 0.1)
    assert v == pytest.approx(-0.05 + math.sqrt(0.0025 + 1.02 + 0.04))
    assert (v - 0.2) * 0.1 + (v * v - 0.04) / 1.0 == pytest.approx(1.0)
    # Without a lag the classic sqrt(2 a d + v_end^2); at d = 0 (or before it) the end speed.
    assert braking_speed_mps(4.0, 0.0, 0.5, 0.0) == pytest.approx(2.0)
    assert braking_speed_mps(0.0, 0.3, 0.5, 0.1) == pytest.approx(0.3)
    assert braking_speed_mps(-2.0, 0.3, 0.5, 0.1) == pytest.approx(0.3)
    # An unlimited deceleration: the lag alone, (v - v_end) T <= d; no lag: no bound.
    assert braking_speed_mps(1.0, 0.2, INF, 0.1) == pytest.approx(10.2)
    assert braking_speed_mps(-1.0, 0.2, INF, 0.1) == pytest.approx(0.2)
    assert braking_speed_mps(1.0, 0.2, INF, 0.0) == INF


def test_accelerating_speed_is_sqrt_v0_squared_plus_two_a_d() -> None:
    assert accelerating_speed_mps(1.0, 0.3, 0.5) == pytest.approx(math.sqrt(1.09))
    assert accelerating_speed_mps(-1.0, 0.3, 0.5) == pytest.approx(0.3)
    assert accelerating_speed_mps(2.0, 0.0, 1.0) == pytest.approx(2.0)
    assert accelerating_speed_mps(1.0, 0.3, INF) == INF


def test_smoothing_is_one_exact_first_order_step() -> None:
    assert smoothed_speed_mps(0.2, 1.0, 0.1, 0.2) == pytest.approx(0.2 + 0.8 * (1.0 - math.exp(-0.5)))
    assert smoothed_speed_mps(1.0, 0.2, 0.2, 0.2) == pytest.approx(0.2 + 0.8 * math.exp(-1.0))
    assert smoothed_speed_mps(0.2, 1.0, 0.1, 0.0) == 1.0
    assert smoothed_speed_mps(0.2, 1.0, 0.1, -1.0) == 1.0


def test_the_lead_is_free_then_bounded_linearly() -> None:
    assert lead_factor(0.5, 1.0, 2.0) == 1.0
    assert lead_factor(1.0, 1.0, 2.0) == 1.0
    assert lead_factor(1.25, 1.0, 2.0) == pytest.approx(0.75)
    assert lead_factor(1.5, 1.0, 3.0) == pytest.approx(0.75)
    assert lead_factor(2.0, 1.0, 2.0) == 0.0
    assert lead_factor(3.0, 1.0, 2.0) == 0.0
    assert lead_factor(-1.0, 0.0, 1.0) == 1.0
    # No room between the two (free = most, as a path allowing no lead has): up to it all, past it none.
    assert lead_factor(0.0, 0.0, 0.0) == 1.0
    assert lead_factor(0.5, 0.5, 0.5) == 1.0
    assert lead_factor(0.5000001, 0.5, 0.5) == 0.0


def test_corner_curvature_ramps_holds_and_ramps_down() -> None:
    # Peak 2, ramps of 1 m, 0.5 m at the peak: length 2.5.
    assert corner_curvature(0.0, 2.0, 1.0, 0.5) == 0.0
    assert corner_curvature(0.25, 2.0, 1.0, 0.5) == pytest.approx(0.5)
    assert corner_curvature(1.0, 2.0, 1.0, 0.5) == 2.0
    assert corner_curvature(1.5, 2.0, 1.0, 0.5) == 2.0
    assert corner_curvature(1.75, 2.0, 1.0, 0.5) == pytest.approx(1.5)
    assert corner_curvature(2.5, 2.0, 1.0, 0.5) == pytest.approx(0.0)
    assert corner_curvature(3.0, 2.0, 1.0, 0.5) == 0.0
    # No ramps: the peak over the arc, nothing past it.
    assert corner_curvature(0.0, 2.0, 0.0, 0.5) == 2.0
    assert corner_curvature(0.5, 2.0, 0.0, 0.5) == 2.0
    assert corner_curvature(0.6, 2.0, 0.0, 0.5) == 0.0
    # Before the start with no ramps: the peak, not a division by the zero ramp.
    assert corner_curvature(-0.1, 2.0, 0.0, 0.5) == 2.0
    # At the end of a ramp the curvature is the peak itself, not the ramp's rounding of it
    # (0.1 * 3 / 3 is 0.10000000000000002 in floats).
    assert corner_curvature(3.0, 0.1, 3.0, 1.0) == 0.1


def test_transition_length_is_v_squared_kappa_over_alpha() -> None:
    assert transition_length_m(2.0, 0.5, LIMITS) == pytest.approx(0.25)
    assert transition_length_m(2.0, 0.05, LIMITS) == 0.01  # 0.0025 m: the floor, 1 cm
    assert transition_length_m(2.0, 0.5, limits(max_ang_accel_radps2=INF)) == 0.01


def test_a_corner_without_ramps_is_a_circular_arc() -> None:
    # 90 degrees right at kappa 2: a quarter circle of radius 0.5 to (0.5, 0.5), heading pi/2;
    # it starts R tan(45) = 0.5 before the vertex and passes R (sqrt 2 - 1) from it.
    xs, ys, thetas, kappas, ds = integrate_corner(math.pi / 2.0, 2.0, 0.0, 200)
    assert len(xs) == len(ys) == len(thetas) == len(kappas) == 201
    assert ds == pytest.approx(math.pi / 4.0 / 200)
    assert (xs[0], ys[0], thetas[0]) == (0.0, 0.0, 0.0)
    assert (xs[-1], ys[-1]) == (pytest.approx(0.5, abs=1e-5), pytest.approx(0.5, abs=1e-5))
    assert thetas[-1] == pytest.approx(math.pi / 2.0, abs=1e-12)
    assert xs[100] == pytest.approx(0.5 * math.sin(math.pi / 4.0), abs=1e-5)
    assert ys[100] == pytest.approx(0.5 * (1.0 - math.cos(math.pi / 4.0)), abs=1e-5)
    assert set(kappas[1:-1]) == {2.0}  # (the last sample is at the arc's end, either side of it)
    assert kappas[0] == 0.0
    tangent_m, deviation = corner_fit(math.pi / 2.0, xs, ys)
    assert tangent_m == pytest.approx(0.5, abs=1e-5)
    assert deviation == pytest.approx(0.5 * (math.sqrt(2.0) - 1.0), abs=1e-5)


def test_a_left_corner_is_the_mirror_image() -> None:
    xs, ys, thetas, kappas, _ = integrate_corner(-math.pi / 2.0, 2.0, 0.0, 200)
    assert (xs[-1], ys[-1]) == (pytest.approx(0.5, abs=1e-5), pytest.approx(-0.5, abs=1e-5))
    assert thetas[-1] == pytest.approx(-math.pi / 2.0, abs=1e-12)
    assert set(kappas[1:-1]) == {-2.0}
    T, deviation = corner_fit(-math.pi / 2.0, xs, ys)
    assert (T, deviation) == (pytest.approx(0.5, abs=1e-5), pytest.approx(0.5 * (math.sqrt(2.0) - 1.0), abs=1e-5))


def test_a_corner_with_ramps_turns_by_the_whole_angle() -> None:
    # Ramps of 0.2 m each turn kappa * 0.2 / 2 = 0.2 rad; the arc turns pi/2 - 0.4 over
    # (pi/2 - 0.4) / 2 m; the whole is 2 * 0.2 + pi/4 - 0.2 long.
    _, _, thetas, kappas, ds = integrate_corner(math.pi / 2.0, 2.0, 0.2, 400)
    assert ds * 400 == pytest.approx(0.2 + math.pi / 4.0)
    assert thetas[-1] == pytest.approx(math.pi / 2.0, abs=1e-5)
    assert max(kappas) == pytest.approx(2.0)
    assert kappas[0] == 0.0 and kappas[-1] == pytest.approx(0.0, abs=1e-9)
    # Halfway up the first ramp (0.1 m) the curvature is half the peak.
    assert kappas[round(0.1 / ds)] == pytest.approx(1.0, abs=0.02)
    # A ramp longer than the whole turn allows is cut to turn / kappa (no arc left).
    _, _, thetas, kappas, ds = integrate_corner(0.5, 1.0, 3.0, 100)
    assert ds * 100 == pytest.approx(1.0)
    assert thetas[-1] == pytest.approx(0.5, abs=1e-9)
    assert max(kappas) == pytest.approx(1.0)


def test_the_gentlest_corner_within_the_tolerance() -> None:
    kappa, tangent_m, speed, xs, ys, thetas, kappas, _ = corner_piece(math.pi / 2.0, 5.0, LIMITS)
    _, deviation = corner_fit(math.pi / 2.0, xs, ys)
    # Passes within the 5 cm, and barely: a gentler one would not.
    assert deviation <= 0.05 + 1e-6
    assert deviation == pytest.approx(0.05, abs=2e-3)
    assert tangent_m <= 5.0
    assert speed == pytest.approx(corner_speed_mps(kappa, LIMITS))
    assert thetas[-1] == pytest.approx(math.pi / 2.0, abs=1e-4)
    assert max(kappas) == pytest.approx(kappa)
    assert len(xs) >= 201
    # Where the room is what binds (a loose tolerance): the curve starts just inside it.
    _, T_room, *_ = corner_piece(math.pi / 2.0, 0.3, limits(corner_tolerance_m=0.5))
    assert T_room <= 0.3
    assert T_room == pytest.approx(0.3, abs=3e-3)
    # A tighter tolerance gives a sharper corner.
    assert corner_piece(math.pi / 2.0, 5.0, limits(corner_tolerance_m=0.02))[0] > kappa


def test_a_straight_piece_and_an_arc_piece() -> None:
    straight = Piece(3.0, 2.0, 1.0, 1.0, math.pi / 2.0, 0.0)
    assert straight.s_end_m == 5.0
    assert straight.pose_at(1.0) == (pytest.approx(1.0), 2.0, math.pi / 2.0)
    assert straight.closest_along_m(0.5, 2.5) == pytest.approx(1.5)
    assert straight.closest_along_m(0.5, -2.5) == 0.0
    assert straight.closest_along_m(0.5, 9.5) == 2.0
    # A right arc of radius 2 from the origin heading north: centre (0, 2); a quarter turn
    # (along pi) ends at (2, 2) heading east.
    arc = Piece(0.0, 4.0, 0.0, 0.0, 0.0, 0.5)
    assert arc.pose_at(math.pi) == (pytest.approx(2.0), pytest.approx(2.0), pytest.approx(math.pi / 2.0))
    assert arc.closest_along_m(3.0, 2.0) == pytest.approx(math.pi)
    assert arc.closest_along_m(0.5, 2.0) == pytest.approx(math.pi)  # inside the circle too
    # A left arc: centre (0, -2), the quarter turn ends at (2, -2) heading west... -pi/2.
    left = Piece(0.0, 4.0, 0.0, 0.0, 0.0, -0.5)
    assert left.pose_at(math.pi) == (pytest.approx(2.0), pytest.approx(-2.0), pytest.approx(-math.pi / 2.0))
    assert left.closest_along_m(3.0, -2.0) == pytest.approx(math.pi)
    # Just behind the start: clamped to it. Far behind it (sweep -1.5 rad, along -3 < -length / 2):
    # taken the other way round, 4 pi - 3 m on, clamped to the end.
    behind = (2.0 * math.sin(-0.3), 2.0 - 2.0 * math.cos(-0.3))
    assert arc.closest_along_m(*behind) == 0.0
    far_behind = (2.0 * math.sin(-1.5), 2.0 - 2.0 * math.cos(-1.5))
    assert arc.closest_along_m(*far_behind) == 4.0
    # On a longer arc (7 m: -3 is within half of it) the same point is behind the start.
    assert Piece(0.0, 7.0, 0.0, 0.0, 0.0, 0.5).closest_along_m(*far_behind) == 0.0


def test_a_corner_piece_interpolates_its_samples() -> None:
    piece = CornerPiece(10.0, 2.0, (0.0, 1.0, 2.0), (0.0, 0.0, 1.0), (0.0, 0.5, 1.0), (0.0, 2.0, 0.0), 1.0, 2.0)
    assert piece.s_end_m == 12.0
    assert piece.pose_at(0.5) == (0.5, 0.0, 0.25)
    assert piece.pose_at(1.5) == (1.5, 0.5, 0.75)
    assert piece.pose_at(2.0) == (2.0, 1.0, 1.0)
    assert piece.pose_at(-1.0) == (0.0, 0.0, 0.0)
    assert piece.pose_at(5.0) == (2.0, 1.0, 1.0)
    assert (piece.kappa_at(0.5), piece.kappa_at(1.0), piece.kappa_at(1.5), piece.kappa_at(1.75)) == (1.0, 2.0, 1.0, 0.5)
    assert piece.closest_along_m(1.9, 0.8) == 2.0
    assert piece.closest_along_m(0.9, 0.1) == 1.0
    assert piece.closest_along_m(-5.0, 0.0) == 0.0
    # Samples of unequal counts are refused, not silently cut short.
    broken = CornerPiece(0.0, 2.0, (0.0, 1.0, 2.0), (0.0, 0.0), (0.0, 0.5, 1.0), (0.0, 2.0, 0.0), 1.0, 2.0)
    with pytest.raises(ValueError, match="zip"):
        broken.closest_along_m(0.0, 0.0)


def test_smoothed_pieces_of_an_ell() -> None:
    path = Polyline([(0.0, 0.0), (4.0, 0.0), (4.0, 4.0)])
    pieces = smoothed_pieces(path, LIMITS)
    assert [type(p) for p in pieces] == [Piece, CornerPiece, Piece]
    first, corner, last = pieces
    assert isinstance(corner, CornerPiece)
    T = 4.0 - first.length_m
    assert 0.0 < T < 4.0
    assert last.length_m == pytest.approx(4.0 - T)
    # Contiguous in arc length and in space, headings continuous.
    assert first.s_start_m == 0.0 and corner.s_start_m == first.s_end_m and last.s_start_m == corner.s_end_m
    assert first.pose_at(first.length_m) == pytest.approx(corner.pose_at(0.0), abs=1e-9)
    assert corner.pose_at(corner.length_m) == pytest.approx(last.pose_at(0.0), abs=1e-3)
    assert (last.x_m, last.y_m, last.heading_rad) == (pytest.approx(4.0), pytest.approx(T), pytest.approx(math.pi / 2))
    assert corner.kappa_radpm > 0.0  # a right turn
    # The curve passes within the tolerance of the vertex.
    assert min(math.hypot(x - 4.0, y) for x, y in zip(corner.xs, corner.ys, strict=True)) <= 0.05 + 1e-6
    # A left turn: a negative curvature; a straight path: one piece.
    left = smoothed_pieces(Polyline([(0.0, 0.0), (4.0, 0.0), (4.0, -4.0)]), LIMITS)
    assert isinstance(left[1], CornerPiece) and left[1].kappa_radpm < 0.0
    straight = smoothed_pieces(Polyline([(0.0, 0.0), (2.0, 0.0), (5.0, 0.0)]), LIMITS)
    assert [(p.s_start_m, p.length_m) for p in straight] == [(0.0, 2.0), (2.0, 3.0)]


def test_inner_legs_are_shared_between_their_two_corners() -> None:
    # North 4, east 1, south 4: the short inner leg gives each corner half of it as room.
    path = Polyline([(0.0, 0.0), (4.0, 0.0), (4.0, 1.0), (0.0, 1.0)])
    pieces = smoothed_pieces(path, limits(corner_tolerance_m=0.5))
    corners = [p for p in pieces if isinstance(p, CornerPiece)]
    assert len(corners) == 2
    first_leg = pieces[0]
    tangent_m = 4.0 - first_leg.length_m
    assert tangent_m <= 0.5 * 0.999 + 1e-9
    assert tangent_m == pytest.approx(0.5 * 0.999, abs=5e-3)
    assert pieces[-1].length_m == pytest.approx(4.0 - tangent_m)
    assert sum(p.length_m for p in pieces) == pytest.approx(pieces[-1].s_end_m)


def long_straight() -> tuple[list[Piece], list[float]]:
    return [Piece(0.0, 100.0, 0.0, 0.0, 0.0, 0.0)], [1.0]


def test_planned_speed_reaches_v0_on_a_long_straight_and_brakes_to_the_end() -> None:
    pieces, caps = long_straight()
    assert planned_speed_mps(50.0, pieces, caps, 100.0, LIMITS) == 1.0
    assert planned_speed_mps(99.0, pieces, caps, 100.0, LIMITS) == pytest.approx(-0.05 + math.sqrt(1.0025))
    assert planned_speed_mps(100.0, pieces, caps, 100.0, LIMITS) == 0.0
    assert planned_speed_mps(101.0, pieces, caps, 100.0, LIMITS) == 0.0
    # The braking distance from v0 = 1: v T + v^2 / (2 a) = 0.1 + 1.0 = 1.1 m; from there on below v0.
    assert planned_speed_mps(100.0 - 1.1 - 1e-6, pieces, caps, 100.0, LIMITS) == 1.0
    assert planned_speed_mps(100.0 - 1.1 + 1e-3, pieces, caps, 100.0, LIMITS) < 1.0


def test_planned_speed_slows_for_a_slow_piece_and_accelerates_after_it() -> None:
    pieces = [Piece(0.0, 10.0, 0.0, 0.0, 0.0, 0.0), Piece(10.0, 2.0, 10.0, 0.0, 0.0, 0.0),
              Piece(12.0, 10.0, 12.0, 0.0, 0.0, 0.0)]
    caps = [1.0, 0.3, 1.0]

    def speed(s: float) -> float:
        return planned_speed_mps(s, pieces, caps, 22.0, LIMITS)

    assert speed(5.0) == 1.0
    # 0.5 m before the slow piece: braking to 0.3, -0.05 + sqrt(0.0025 + 1 (0.5 + 0.03) + 0.09).
    assert speed(9.5) == pytest.approx(-0.05 + math.sqrt(0.6225))
    assert speed(10.0) == pytest.approx(0.3)
    assert speed(11.0) == 0.3
    # 0.5 m after it: sqrt(0.09 + 2 * 0.5 * 0.5).
    assert speed(12.5) == pytest.approx(math.sqrt(0.59))
    assert speed(12.0) == pytest.approx(0.3)
    assert speed(18.0) == 1.0
    assert speed(21.5) == pytest.approx(-0.05 + math.sqrt(0.0025 + 0.5))


def test_defaults_of_the_profile_limits() -> None:
    p = ProfileLimits(1.0, 1.0, 1.0, 0.5, 1.0, 1.0)
    assert (p.actuator_lag_s, p.corner_tolerance_m, p.speed_smoothing_s) == (0.0, 0.05, 0.2)


def test_from_rover_scales_each_limit_by_the_margin() -> None:
    rover = RoverLimits(max_speed_mps=1.5, max_turn_rate_radps=3.0, max_wheel_speed_radps=20.0, max_accel_mps2=2.0,
                        max_ang_accel_radps2=5.0, wheel_radius_m=0.05, track_width_m=0.3)
    p = ProfileLimits.from_rover(rover, v0_mps=1.0, actuator_lag_s=0.0, corner_tolerance_m=0.05, margin=0.5)
    assert (p.max_turn_rate_radps, p.max_wheel_rim_mps, p.max_accel_mps2, p.max_ang_accel_radps2) == (
        pytest.approx(1.5), pytest.approx(0.5), pytest.approx(1.0), pytest.approx(2.5))


def test_pieces_away_from_the_origin_and_off_the_axes() -> None:
    # A straight from (1, 1) heading north-east: 1.5 m along it and 0.3 m to the side is 1.5 on.
    c, s = math.cos(math.pi / 4.0), math.sin(math.pi / 4.0)
    diagonal = Piece(0.0, 3.0, 1.0, 1.0, math.pi / 4.0, 0.0)
    assert diagonal.closest_along_m(1.0 + 1.5 * c - 0.3 * s, 1.0 + 1.5 * s + 0.3 * c) == pytest.approx(1.5)
    assert diagonal.pose_at(2.0) == (pytest.approx(1.0 + 2.0 * c), pytest.approx(1.0 + 2.0 * s), math.pi / 4.0)
    # A right arc of radius 2 from (1, 2) heading east: centre (-1, 2); a quarter turn ends at
    # (-1, 4) heading south (pi).
    right = Piece(0.0, 4.0, 1.0, 2.0, math.pi / 2.0, 0.5)
    assert right.pose_at(math.pi) == (pytest.approx(-1.0), pytest.approx(4.0), pytest.approx(math.pi))
    assert right.pose_at(0.0) == (pytest.approx(1.0), pytest.approx(2.0), math.pi / 2.0)
    assert right.closest_along_m(-1.0, 5.0) == pytest.approx(math.pi)
    assert right.closest_along_m(-1.0 + 3.0 * math.sin(1.0), 2.0 + 3.0 * math.cos(1.0)) == pytest.approx(
        2.0 * (math.pi / 2.0 - 1.0))
    # A left arc from there: centre (3, 2); a quarter turn ends at (3, 4) heading north (0).
    left = Piece(0.0, 4.0, 1.0, 2.0, math.pi / 2.0, -0.5)
    assert left.pose_at(math.pi) == (pytest.approx(3.0), pytest.approx(4.0), pytest.approx(0.0, abs=1e-12))
    assert left.closest_along_m(3.0, 5.0) == pytest.approx(math.pi)


def test_an_arcs_closest_point_round_the_far_side() -> None:
    # A right arc of radius 2 and 8 m (4 rad) from the origin heading north: the point at heading
    # -2.5 rad on its circle is on the arc itself, 2 pi - 2.5 rad round: 4 pi - 5 m along.
    arc = Piece(0.0, 8.0, 0.0, 0.0, 0.0, 0.5)
    on_arc = (2.0 * math.sin(-2.5), 2.0 - 2.0 * math.cos(-2.5))
    assert arc.closest_along_m(*on_arc) == pytest.approx(4.0 * math.pi - 5.0)
    assert arc.pose_at(4.0 * math.pi - 5.0)[:2] == pytest.approx(on_arc)
    # Exactly half the arc's length behind the start (radius 1, the point at phi = -3 pi / 4 from
    # the centre): still taken as behind, clamped to the start.
    behind_rad = wrap_angle_rad(math.atan2(-1.0, -1.0) + math.pi / 2.0)
    unit = Piece(0.0, -2.0 * behind_rad, 0.0, 0.0, 0.0, 1.0)
    assert unit.closest_along_m(-1.0, 0.0) == 0.0


def test_a_corner_pieces_closest_sample_counts_both_coordinates() -> None:
    piece = CornerPiece(0.0, 1.0, (0.0, 0.5, 1.0), (0.0, 0.0, 0.5), (0.0, 0.0, 1.0), (0.0, 1.0, 0.0), 0.5, 1.0)
    # (1, -0.4): squared distances 1.16, 0.41, 0.81: the middle sample, 0.5 m along.
    assert piece.closest_along_m(1.0, -0.4) == 0.5
    # Halfway between the first two samples: the first is kept.
    assert piece.closest_along_m(0.25, 0.0) == 0.0
    assert piece.closest_along_m(1.1, 0.6) == 1.0
    # (1, 0.9), above every sample: squared distances 1.81, 1.06, 0.16: the last.
    assert piece.closest_along_m(1.0, 0.9) == 1.0


def test_a_long_room_still_gives_the_gentlest_corner_and_no_room_the_sharpest() -> None:
    # 100 m of room: the tolerance binds, as with 5 m (the search starts gentle enough).
    kappa_far, _, _, xs, ys, *_ = corner_piece(math.pi / 2.0, 100.0, LIMITS)
    assert corner_fit(math.pi / 2.0, xs, ys)[1] == pytest.approx(0.05, abs=2e-3)
    assert kappa_far == pytest.approx(corner_piece(math.pi / 2.0, 5.0, LIMITS)[0], rel=1e-6)
    # A tenth of a millimetre of room: no curve fits; the sharpest searched, kappa = 1000 1/m.
    assert corner_piece(math.pi / 2.0, 1e-4, LIMITS)[0] == pytest.approx(1000.0)


def test_corner_fit_refuses_unequal_samples() -> None:
    with pytest.raises(ValueError, match="zip"):
        corner_fit(math.pi / 2.0, [0.0, 0.5, 0.5], [0.0, 0.5])


def test_a_sixty_degree_arc_fits_at_r_tan_30() -> None:
    # Radius 0.5: it starts R tan(30 deg) before the vertex and passes R (1 / cos(30 deg) - 1) from it.
    xs, ys, *_ = integrate_corner(math.pi / 3.0, 2.0, 0.0, 400)
    tangent_m, deviation = corner_fit(math.pi / 3.0, xs, ys)
    assert tangent_m == pytest.approx(0.5 * math.tan(math.pi / 6.0), abs=1e-5)
    assert deviation == pytest.approx(0.5 * (1.0 / math.cos(math.pi / 6.0) - 1.0), abs=1e-5)


def test_the_corner_curve_is_sampled_every_5_mm_between_200_and_5000_samples() -> None:
    kappa, *_, xs, _, _, _, ds = corner_piece(math.pi / 2.0, 50.0, limits(corner_tolerance_m=2.0))
    samples = int(math.pi / 2.0 / kappa / 0.005) + 1
    assert 200 < samples < 5000
    assert len(xs) == samples + 1
    assert ds < 0.0051
    kappa, *_, xs, _, _, _, _ = corner_piece(math.pi / 2.0, 500.0, limits(corner_tolerance_m=20.0))
    assert int(math.pi / 2.0 / kappa / 0.005) + 1 > 5000
    assert len(xs) == 5001
    # A sharp corner: 200 samples however short.
    assert len(corner_piece(math.pi / 2.0, 5.0, limits(corner_tolerance_m=0.01))[3]) == 201


def test_smoothed_pieces_turn_by_the_heading_change_from_any_heading() -> None:
    # East 4 then north 4: a left turn of 90 degrees (negative), whatever the first heading.
    pieces = smoothed_pieces(Polyline([(0.0, 0.0), (0.0, 4.0), (4.0, 4.0)]), LIMITS)
    corner = pieces[1]
    assert isinstance(corner, CornerPiece) and corner.kappa_radpm < 0.0
    assert corner.thetas[-1] == pytest.approx(0.0, abs=1e-4)
    # A half-radian turn is a corner too.
    h = 0.5
    pieces = smoothed_pieces(Polyline([(0.0, 0.0), (4.0, 0.0), (4.0 + 4.0 * math.cos(h), 4.0 * math.sin(h))]), LIMITS)
    assert [type(p) for p in pieces] == [Piece, CornerPiece, Piece]


def test_the_first_and_last_legs_give_their_corner_all_their_length() -> None:
    loose = limits(corner_tolerance_m=1.0)
    # A 1 m first leg and a 10 m last one: the room is the whole first leg (times 0.999).
    pieces = smoothed_pieces(Polyline([(0.0, 0.0), (1.0, 0.0), (1.0, 10.0)]), loose)
    tangent_m = 1.0 - pieces[0].length_m
    assert tangent_m == pytest.approx(0.999, abs=1e-2)
    # And the mirror: a 10 m first leg, a 1 m last one.
    pieces = smoothed_pieces(Polyline([(0.0, 0.0), (10.0, 0.0), (10.0, 1.0)]), loose)
    tangent_m = 10.0 - pieces[0].length_m
    assert tangent_m == pytest.approx(0.999, abs=1e-2)


def assert_contiguous(pieces: list[Piece | CornerPiece]) -> None:
    for before, after in itertools.pairwise(pieces):
        assert after.s_start_m == pytest.approx(before.s_end_m, abs=1e-12)
        end = before.pose_at(before.length_m)
        start = after.pose_at(0.0)
        assert start[:2] == pytest.approx(end[:2], abs=2e-3)
        assert wrap_angle_rad(start[2] - end[2]) == pytest.approx(0.0, abs=2e-3)


def test_pieces_are_contiguous_through_unequal_corners() -> None:
    # A 90 degree right turn, then a 30 degree left one: different tangent lengths each side.
    h = math.radians(60.0)
    path = Polyline([(0.0, 0.0), (4.0, 0.0), (4.0, 4.0), (4.0 + 4.0 * math.cos(h), 4.0 + 4.0 * math.sin(h))])
    pieces = smoothed_pieces(path, LIMITS)
    assert [type(p) for p in pieces] == [Piece, CornerPiece, Piece, CornerPiece, Piece]
    assert_contiguous(pieces)
    assert pieces[-1].pose_at(pieces[-1].length_m)[:2] == pytest.approx(path.points[-1])


def test_an_inner_leg_used_up_by_its_corners_leaves_a_sliver() -> None:
    path = Polyline([(0.0, 0.0), (4.0, 0.0), (4.0, 1.0), (0.0, 1.0)])
    pieces = smoothed_pieces(path, limits(corner_tolerance_m=0.5))
    assert_contiguous(pieces)
    straights = [p for p in pieces if isinstance(p, Piece)]
    assert len(straights) in (2, 3)
    if len(straights) == 3:
        assert straights[1].length_m < 0.01
    assert pieces[-1].pose_at(pieces[-1].length_m)[:2] == pytest.approx((0.0, 1.0))


def test_at_a_slow_pieces_end_the_next_piece_rules_without_an_acceleration_limit() -> None:
    pieces = [Piece(0.0, 2.0, 0.0, 0.0, 0.0, 0.0), Piece(2.0, 10.0, 2.0, 0.0, 0.0, 0.0)]
    free = limits(max_accel_mps2=INF, actuator_lag_s=0.0)
    # Leaving the slow piece at its end an unlimited acceleration allows anything: the next cap.
    assert planned_speed_mps(2.0, pieces, [0.3, 1.0], 12.0, free) == 1.0
    assert planned_speed_mps(1.999, pieces, [0.3, 1.0], 12.0, free) == 0.3
    with pytest.raises(ValueError, match="zip"):
        planned_speed_mps(1.0, pieces, [0.3], 12.0, free)


def test_a_pieces_influence_is_the_lagged_braking_distance_from_the_top_speed() -> None:
    # Top speed 1, 0.5 m/s^2, a 0.1 s lag: from 1 down to 0.4 takes 0.6 * 0.1 + (1 - 0.16) / 1 = 0.9 m.
    assert influence_m(0.4, LIMITS) == pytest.approx(0.06 + 0.84, rel=1e-12)
    assert influence_m(0.4, limits(max_accel_mps2=INF)) == pytest.approx(0.06, rel=1e-12)  # the lag's part only
    # A cap above the top speed has no excess to brake off: the lag adds nothing, the rest is negative.
    assert influence_m(1.5, LIMITS) == pytest.approx((1.0 - 2.25) / 1.0, rel=1e-12)
    assert influence_m(1.0, LIMITS) == 0.0


@pytest.mark.parametrize("cap", [0.0, 0.2, 0.55, 0.9])
@pytest.mark.parametrize("profile", [LIMITS, limits(actuator_lag_s=0.0),
                                     limits(actuator_lag_s=0.4, max_accel_mps2=2.0)])
def test_from_a_pieces_influence_on_its_braking_curve_is_at_the_top_speed(cap: float, profile: ProfileLimits) -> None:
    """planned_speed looks only at the pieces within their influence: exactly where a piece stops mattering."""
    reach = influence_m(cap, profile)
    v_max, a, lag = profile.max_speed_mps, profile.max_accel_mps2, profile.actuator_lag_s
    assert braking_speed_mps(reach, cap, a, lag) == pytest.approx(v_max, rel=1e-12)
    assert braking_speed_mps(0.99 * reach, cap, a, lag) < v_max
