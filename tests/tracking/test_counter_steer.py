"""A car's corners: where its tightest curve cuts a corner by more than the tolerance, it swings
wide first, so that it passes as near the two legs as its curvature lets it."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from service.tracking.geometry import PathTracker, Polyline
from service.tracking.limits import RoverLimits
from service.tracking.paths import PlannedWaypointPath
from service.tracking.speed_profile import (
    CornerPiece,
    ProfileLimits,
    corner_cross_track_m,
    corner_fit_of,
    corner_speed_mps,
    counter_steer_knots,
    counter_steer_rad,
    counter_steered_curve,
    integrate_corner,
    piece_speed_cap_mps,
    transition_length_m,
    wide_corner_piece,
)

CAR = RoverLimits(max_speed_mps=1.5, max_turn_rate_radps=1.5, max_wheel_speed_radps=20.0, max_accel_mps2=1.0,
                  max_ang_accel_radps2=2.0, min_turn_radius_m=0.9)
CAR_PROFILE = ProfileLimits.from_rover(CAR, 1.0, actuator_lag_s=0.23, corner_tolerance_m=0.1)
KAPPA = CAR_PROFILE.max_curvature_radpm
TRANSITION_M = transition_length_m(KAPPA, corner_speed_mps(KAPPA, CAR_PROFILE), CAR_PROFILE)


def _trapezoid_area(s: list[float], kappa: list[float]) -> float:
    return sum(0.5 * (k0 + k1) * (s1 - s0) for s0, s1, k0, k1 in zip(s, s[1:], kappa, kappa[1:], strict=False))


def _away_area(s: list[float], kappa: list[float]) -> float:
    """The area of the curvature's part below zero (how far it turns away), segment by segment."""
    area = 0.0
    for s0, s1, k0, k1 in zip(s, s[1:], kappa, kappa[1:], strict=False):
        if k0 <= 0.0 and k1 <= 0.0:
            area -= 0.5 * (k0 + k1) * (s1 - s0)
        elif k0 < 0.0 or k1 < 0.0:  # crosses zero: the triangle on the negative side
            negative = min(k0, k1)
            area -= 0.5 * negative * (s1 - s0) * negative / (negative - max(k0, k1))
    return area


def _path_cross_track_max_m(points: list[tuple[float, float]], path: PlannedWaypointPath) -> float:
    """Every 5 mm of the planned path, its distance to the polyline."""
    follower = PathTracker(Polyline(points))
    worst = 0.0
    for piece in path.pieces:
        for along in np.linspace(0.0, piece.length_m, max(2, int(piece.length_m / 0.005))):
            x, y, _ = piece.pose_at(float(along))
            worst = max(worst, abs(follower.project(x, y).distance_m))
    return worst


@pytest.mark.parametrize("counter_deg", [0.0, 0.5, 5.0, 13.0, 40.0, 90.0])
@pytest.mark.parametrize("turn_deg", [20.0, 90.0, -135.0])
def test_the_knots_turn_by_the_corner_and_change_curvature_no_faster_than_a_plain_corner(turn_deg: float,
                                                                                      counter_deg: float) -> None:
    turn, counter = math.radians(turn_deg), math.radians(counter_deg)
    s, kappa = counter_steer_knots(turn, KAPPA, TRANSITION_M, counter)
    # The signed turn: away by the counter angle, twice, towards by the rest; in all, the corner.
    assert _trapezoid_area(s, kappa) == pytest.approx(abs(turn), abs=1e-12)
    if counter > 0.0:
        assert min(kappa) < 0.0
        assert _away_area(s, kappa) == pytest.approx(2.0 * counter, rel=1e-9)
    else:
        assert min(kappa) == 0.0
    assert max(abs(k) for k in kappa) <= KAPPA * (1 + 1e-12)
    # Each level as high as its area lets it be (the shortest curve), held only at the peak curvature.
    slope = KAPPA / TRANSITION_M
    assert max(kappa) == pytest.approx(min(KAPPA, math.sqrt((abs(turn) + 2.0 * counter) * slope)), rel=1e-12)
    assert -min(kappa) == pytest.approx(min(KAPPA, math.sqrt(counter * slope)), rel=1e-12, abs=1e-15)
    holds = [k0 for s0, s1, k0, k1 in zip(s, s[1:], kappa, kappa[1:], strict=False) if k0 == k1 != 0.0 and s1 > s0]
    assert all(abs(level) == KAPPA for level in holds)
    slopes = [abs(k1 - k0) / (s1 - s0) for s0, s1, k0, k1 in zip(s, s[1:], kappa, kappa[1:], strict=False)
              if s1 > s0]
    assert max(slopes) <= KAPPA / TRANSITION_M * (1 + 1e-9)
    # Symmetric: read backwards, the same curvature.
    assert kappa == pytest.approx(kappa[::-1], abs=1e-12)
    assert [s[-1] - x for x in s[::-1]] == pytest.approx(s, abs=1e-12)
    assert kappa[0] == kappa[-1] == 0.0


def test_the_curve_is_sampled_as_finely_as_asked_within_its_bounds() -> None:
    turn, counter = math.radians(90.0), math.radians(13.0)
    coarse = counter_steered_curve(turn, KAPPA, TRANSITION_M, counter, math.inf)
    assert len(coarse[0]) == 201  # samples_min steps
    fine = counter_steered_curve(turn, KAPPA, TRANSITION_M, counter, 0.005)
    length = counter_steer_knots(turn, KAPPA, TRANSITION_M, counter)[0][-1]
    assert fine[4] <= 0.005 and fine[4] * (len(fine[0]) - 1) == pytest.approx(length)
    assert len(fine[0]) - 1 == int(length / 0.005) + 1
    assert len(counter_steered_curve(turn, KAPPA, TRANSITION_M, counter, 1e-6)[0]) == 5001  # at most 5000 steps


def test_with_no_counter_steer_the_curve_is_the_plain_corner() -> None:
    turn = math.radians(90.0)
    xs, ys, thetas, kappas, _ = counter_steered_curve(turn, KAPPA, TRANSITION_M, 0.0, math.inf, samples_min=400)
    plain = integrate_corner(turn, KAPPA, TRANSITION_M, 400)
    assert xs.tolist() == pytest.approx(plain[0], abs=1e-9)
    assert ys.tolist() == pytest.approx(plain[1], abs=1e-9)
    assert thetas.tolist() == pytest.approx(plain[2], abs=1e-9)
    assert kappas.tolist() == pytest.approx(plain[3], abs=1e-9)


def test_the_cross_track_of_a_curve_is_its_distance_to_the_nearer_leg() -> None:
    turn = math.radians(90.0)
    # The legs: y = 0 up to the vertex (2.1, 0), then x = 2.1 upwards. Points inside, outside, past the ends.
    xs = np.array([0.0, 1.5, 1.8, 2.3, 2.0, 2.1])
    ys = np.array([0.0, 0.1, 0.3, -0.2, 0.5, 3.0])
    start, worst = corner_cross_track_m(turn, xs, ys)
    assert start == pytest.approx(2.1)  # the last point fixes the outgoing leg (x = 2.1), so the vertex
    distances = [min(abs(y) if x <= 2.1 else math.hypot(x - 2.1, y), abs(x - 2.1) if y >= 0 else math.hypot(x - 2.1, y))
                 for x, y in zip(xs, ys, strict=True)]
    assert worst == pytest.approx(max(distances))


def test_the_cross_track_at_an_oblique_corner_measures_to_the_outgoing_leg_through_the_last_point() -> None:
    turn = math.radians(-50.0)
    c, s = math.cos(turn), math.sin(turn)
    vertex = 3.0
    # Along the outgoing leg from (3, 0); beside it (0.2 m to its left and right); before the vertex.
    on_leg = [(vertex + d * c, d * s) for d in (1.0, 2.0, 3.0)]
    beside = [(vertex + 1.5 * c - 0.2 * s, 1.5 * s + 0.2 * c), (vertex + 1.5 * c + 0.3 * s, 1.5 * s - 0.3 * c)]
    before = [(1.0, 0.15), (2.9, -0.25)]
    points = before + beside + on_leg
    xs, ys = np.array([x for x, _ in points]), np.array([y for _, y in points])
    start, worst = corner_cross_track_m(turn, xs, ys)
    assert start == pytest.approx(vertex, abs=1e-12)
    assert worst == pytest.approx(0.3, abs=1e-12)  # the point 0.3 m right of the outgoing leg
    # Past the vertex on the outside of the turn: beyond the incoming leg's end (0.5 m from the
    # vertex, not 0.3 m from the line it lies on), just past the outgoing leg's start (0.499 m from it).
    past = (vertex + 0.4, 0.3)
    assert math.cos(turn) * 0.4 + math.sin(turn) * 0.3 > 0.0
    expected = abs(0.3 * math.cos(turn) - 0.4 * math.sin(turn))
    _, worst_past = corner_cross_track_m(turn, np.append(xs[:-1], [past[0], xs[-1]]),
                                         np.append(ys[:-1], [past[1], ys[-1]]))
    assert worst_past == pytest.approx(expected, abs=1e-12)
    assert expected > 0.49


def test_the_car_swings_wide_and_cuts_a_right_angle_by_half() -> None:
    points = [(0.0, 0.0), (15.0, 0.0), (15.0, 10.0)]
    plain_curve = integrate_corner(math.pi / 2, KAPPA, TRANSITION_M, 400)
    _, plain_cross_track = corner_cross_track_m(math.pi / 2, np.array(plain_curve[0]), np.array(plain_curve[1]))
    path = PlannedWaypointPath(points, 1.0, 0.5, CAR_PROFILE)
    corner = next(p for p in path.pieces if isinstance(p, CornerPiece))
    planned = _path_cross_track_max_m(points, path)
    assert plain_cross_track > 0.3  # the tightest plain curve at 1.125 m: about 0.34 m inside
    assert planned <= 0.52 * plain_cross_track
    # It first turns away from the corner (left, in NED), never tighter than the car can, and no slower.
    assert min(corner.kappas) < 0.0 < max(corner.kappas)
    assert max(abs(k) for k in corner.kappas) <= KAPPA * (1 + 1e-12)
    # Its ramps are as steep as a plain corner's, so its speed is the plain corner's.
    ramp_cap = math.sqrt(CAR_PROFILE.max_ang_accel_radps2 * TRANSITION_M / KAPPA)
    assert piece_speed_cap_mps(corner, CAR_PROFILE) == pytest.approx(min(corner_speed_mps(KAPPA, CAR_PROFILE),
                                                                         ramp_cap), rel=1e-3)
    _assert_continuous(path)


def _assert_continuous(path: PlannedWaypointPath) -> None:
    """Continuous in position and heading where each piece meets the next (no two corners overlap)."""
    for before, after in zip(path.pieces, path.pieces[1:], strict=False):
        end, start = before.pose_at(before.length_m), after.pose_at(0.0)
        assert math.hypot(end[0] - start[0], end[1] - start[1]) < 1e-4  # (the curve summed in 5 mm steps)
        assert abs(math.remainder(end[2] - start[2], 2 * math.pi)) < 1e-4  # (5 mm steps across its knots)


@pytest.mark.parametrize("turn_deg", [45.0, 90.0, -90.0, 120.0, 160.0])
def test_the_counter_steer_found_is_the_best_angle(turn_deg: float) -> None:
    turn = math.radians(turn_deg)
    counter = counter_steer_rad(turn, KAPPA, 100.0, CAR_PROFILE)

    def cross_track(angle: float) -> float:
        xs, ys, _, _, _ = counter_steered_curve(turn, KAPPA, TRANSITION_M, angle, math.inf)
        return corner_cross_track_m(turn, xs, ys)[1]

    assert counter > 0.0
    scan = min(cross_track(math.radians(a)) for a in np.arange(0.0, 90.01, 0.25))
    assert cross_track(counter) <= scan + 1e-4
    assert cross_track(counter) < 0.6 * cross_track(0.0)


def test_no_counter_steer_where_the_tightest_curve_keeps_to_the_tolerance_or_the_room_is_short() -> None:
    gentle = math.radians(10.0)  # the car's curve passes within 0.1 m of a 10-degree corner
    assert counter_steer_rad(gentle, KAPPA, 100.0, CAR_PROFILE) == 0.0
    assert wide_corner_piece(gentle, KAPPA, 100.0, CAR_PROFILE) is None  # the plain corner stays
    assert wide_corner_piece(math.pi / 2, KAPPA, 100.0, CAR_PROFILE) is not None
    assert counter_steer_rad(math.pi / 2, KAPPA, 0.5, CAR_PROFILE) == 0.0  # not even the plain curve fits
    plain = counter_steered_curve(math.pi / 2, KAPPA, TRANSITION_M, 0.0, math.inf)
    just_plain, _ = corner_cross_track_m(math.pi / 2, plain[0], plain[1])
    assert counter_steer_rad(math.pi / 2, KAPPA, just_plain, CAR_PROFILE) == 0.0  # the plain curve, and no wider
    # A short leg: the wide curve starts no farther before the vertex than there is room.
    unlimited = counter_steered_curve(math.pi / 2, KAPPA, TRANSITION_M,
                                      counter_steer_rad(math.pi / 2, KAPPA, 100.0, CAR_PROFILE), math.inf)
    start_unlimited, _ = corner_cross_track_m(math.pi / 2, unlimited[0], unlimited[1])
    room = 0.5 * (start_unlimited + 1.45)
    squeezed = counter_steer_rad(math.pi / 2, KAPPA, room, CAR_PROFILE)
    assert squeezed > 0.0
    curve = counter_steered_curve(math.pi / 2, KAPPA, TRANSITION_M, squeezed, math.inf)
    assert corner_cross_track_m(math.pi / 2, curve[0], curve[1])[0] <= room


def test_a_rover_that_turns_on_the_spot_never_swings_wide() -> None:
    skid = ProfileLimits.from_rover(RoverLimits(max_speed_mps=1.5, max_turn_rate_radps=1.5, max_wheel_speed_radps=20.0,
                                                max_accel_mps2=1.0, max_ang_accel_radps2=2.0), 1.0, 0.23, 0.1)
    path = PlannedWaypointPath([(0.0, 0.0), (15.0, 0.0), (15.0, 10.0), (0.0, 10.0)], 1.0, 0.5, skid)
    corners = [p for p in path.pieces if isinstance(p, CornerPiece)]
    assert len(corners) == 2
    assert all(min(k * math.copysign(1.0, c.kappa_radpm) for k in c.kappas) >= 0.0 for c in corners)


@pytest.mark.parametrize("points", [
    [(0.0, 0.0), (8.0, 0.0), (8.0, 6.0), (14.0, 1.0), (20.0, 9.0), (12.0, 12.0)],
    # A 135-degree corner whose plain curve alone needs more than half its 6 m leg in.
    [(0.0, 0.0), (10.0, 0.0), (10.0, 6.0), (16.0, 0.0), (22.0, 6.0), (22.0, 12.0)],
])
def test_every_corner_of_a_zigzag_is_cut_about_half_as_much_as_by_its_plain_curve(
        points: list[tuple[float, float]]) -> None:
    polyline, path = Polyline(points), PlannedWaypointPath(points, 1.0, 0.5, CAR_PROFILE)
    follower = PathTracker(polyline)
    corners = [p for p in path.pieces if isinstance(p, CornerPiece)]
    ratios = []
    for i, corner in enumerate(corners, start=1):
        turn = math.remainder(polyline.headings_rad[i] - polyline.headings_rad[i - 1], 2 * math.pi)
        curve = integrate_corner(turn, KAPPA, TRANSITION_M, 400)
        _, plain = corner_cross_track_m(turn, np.array(curve[0]), np.array(curve[1]))
        planned = max(abs(follower.project(x, y).distance_m) for x, y in zip(corner.xs, corner.ys, strict=True))
        ratios.append(planned / plain)
    assert len(ratios) == 4
    # The 130- and 135-degree corners on 6 m legs need more than half of them: they take what
    # their neighbours leave.
    assert max(ratios) < 0.55, ratios
    _assert_continuous(path)


def _corner_starts_m(points: list[tuple[float, float]], path: PlannedWaypointPath) -> list[tuple[float, float]]:
    """Each corner piece's start and end distance from its own vertex (how much of each leg it takes)."""
    corners = [p for p in path.pieces if isinstance(p, CornerPiece)]
    assert len(corners) == len(points) - 2
    taken = []
    for vertex, corner in zip(points[1:-1], corners, strict=True):
        (x0, y0, _), (x1, y1, _) = corner.pose_at(0.0), corner.pose_at(corner.length_m)
        taken.append((math.hypot(x0 - vertex[0], y0 - vertex[1]), math.hypot(x1 - vertex[0], y1 - vertex[1])))
    return taken


def test_wide_corners_share_short_legs_without_overlapping_and_use_whole_end_legs() -> None:
    # A 2.5 m first leg, a 90-degree corner, a 5.5 m leg, a 135-degree corner the other way, a 7 m
    # leg, a 90-degree corner, a 2.5 m last leg. Swung wide, the right angles want about 2.2 m of
    # each leg, the 135-degree corner about 3.5 m: more than the 5.5 m leg leaves it.
    third = (2.5 + 7.0 * math.cos(-math.pi / 4), 5.5 + 7.0 * math.sin(-math.pi / 4))
    points = [(0.0, 0.0), (2.5, 0.0), (2.5, 5.5), third,
              (third[0] + 2.5 * math.cos(math.pi / 4), third[1] + 2.5 * math.sin(math.pi / 4))]
    path = PlannedWaypointPath(points, 1.0, 0.5, CAR_PROFILE)
    taken = _corner_starts_m(points, path)
    legs = [math.dist(a, b) for a, b in itertools.pairwise(points)]
    # The end legs belong wholly to their corner; an inner leg is shared, never overlapped.
    assert taken[0][0] <= legs[0] + 1e-6 and taken[-1][1] <= legs[-1] + 1e-6
    for leg, (out_of_previous, into_next) in enumerate(itertools.pairwise(taken), start=1):
        assert out_of_previous[1] + into_next[0] <= legs[leg] + 1e-6, (leg, taken)
    _assert_continuous(path)
    # The two right angles swing as wide as alone, though their end legs are short.
    follower = PathTracker(Polyline(points))
    corners = [p for p in path.pieces if isinstance(p, CornerPiece)]
    cuts = [max(abs(follower.project(x, y).distance_m) for x, y in zip(c.xs, c.ys, strict=True)) for c in corners]
    alone = counter_steered_curve(math.pi / 2, KAPPA, TRANSITION_M,
                                  counter_steer_rad(math.pi / 2, KAPPA, 100.0, CAR_PROFILE), math.inf)
    _, cut_alone = corner_cross_track_m(math.pi / 2, alone[0], alone[1])
    assert cuts[0] == pytest.approx(cut_alone, abs=2e-3) and cuts[2] == pytest.approx(cut_alone, abs=2e-3)
    # The 135-degree corner takes all the 5.5 m leg leaves it (to 0.2 %), and cuts less than its plain curve.
    assert taken[0][1] + taken[1][0] >= 0.998 * legs[1]
    plain = integrate_corner(-3 * math.pi / 4, KAPPA, TRANSITION_M, 400)
    _, plain_cut = corner_cross_track_m(-3 * math.pi / 4, np.array(plain[0]), np.array(plain[1]))
    assert cuts[1] < 0.8 * plain_cut


def test_a_wide_corner_leaves_the_next_corner_the_start_of_its_plain_curve() -> None:
    # A gentle corner, then two 135-degree corners on a 6.4 m leg, the path's last two. Each wants
    # about 3.5 m of the shared leg swung wide; the first takes what the second's plain curve
    # (about 3 m) leaves it, the second then what the first left.
    shared_m = 6.4
    a = (10.0 + 10.0 * math.cos(math.pi / 6), 10.0 * math.sin(math.pi / 6))
    heading = math.pi / 6 + 3 * math.pi / 4
    b = (a[0] + shared_m * math.cos(heading), a[1] + shared_m * math.sin(heading))
    heading -= 3 * math.pi / 4
    points = [(0.0, 0.0), (10.0, 0.0), a, b, (b[0] + 10.0 * math.cos(heading), b[1] + 10.0 * math.sin(heading))]
    path = PlannedWaypointPath(points, 1.0, 0.5, CAR_PROFILE)
    taken = _corner_starts_m(points, path)
    second_plain_start_m, _ = corner_fit_of(-3 * math.pi / 4, KAPPA, TRANSITION_M, 400)
    left_m = shared_m - second_plain_start_m
    assert 0.998 * left_m <= taken[1][1] <= left_m + 1e-3
    assert shared_m - 0.02 <= taken[1][1] + taken[2][0] <= shared_m + 1e-6
    _assert_continuous(path)
