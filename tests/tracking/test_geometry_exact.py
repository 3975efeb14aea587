"""Path geometry against answers worked out by hand: distances to segments and corners, arc
length, corners, and the corner overshoot a path tracker reports.

Frame: local NED, x north, y east; a positive signed distance is to the right of the
direction of travel, a positive turn is clockwise (a right turn).
"""

from __future__ import annotations

import math

import pytest

from service.tracking.geometry import PathTracker, Polyline, Projection
from service.tracking.types import NonFiniteInputError

#: North 2 m, then east 2 m: one right turn of 90 degrees at (2, 0), arc length 2 there.
ELL = [(0.0, 0.0), (2.0, 0.0), (2.0, 2.0)]
#: North 2 m, then west 2 m: a left turn.
LEFT_ELL = [(0.0, 0.0), (2.0, 0.0), (2.0, -2.0)]
#: A path that crosses itself: its last leg runs south through (2, 0) on the first leg.
CROSSING = [(0.0, 0.0), (4.0, 0.0), (4.0, 2.0), (2.0, 2.0), (2.0, -2.0)]


def test_lengths_starts_and_headings_of_an_ell() -> None:
    path = Polyline(ELL)
    assert path.points == ELL
    assert path.lengths_m == [2.0, 2.0]
    assert path.starts_m == [0.0, 2.0]
    assert path.length_m == 4.0
    assert path.headings_rad == [0.0, pytest.approx(math.pi / 2.0, abs=1e-15)]


def test_repeated_vertices_are_dropped_distinct_ones_kept() -> None:
    assert Polyline([(0.0, 0.0), (0.0, 0.0), (1.0, 0.0), (1.0, 0.0)]).points == [(0.0, 0.0), (1.0, 0.0)]
    # 0.5 nm apart is a repeat, exactly 1 nm apart is not (the threshold is "more than 1e-9").
    assert len(Polyline([(0.0, 0.0), (5e-10, 0.0), (1.0, 0.0)]).points) == 2
    assert Polyline([(0.0, 0.0), (0.5, 0.0), (1.0, 0.0)]).points == [(0.0, 0.0), (0.5, 0.0), (1.0, 0.0)]
    # The first point always stays, even when it is the only one near the origin.
    assert Polyline([(3.0, 4.0), (0.0, 0.0)]).points == [(3.0, 4.0), (0.0, 0.0)]
    assert Polyline([(3.0, 4.0), (0.0, 0.0)]).length_m == 5.0


def test_the_nanometre_threshold_is_strict() -> None:
    with pytest.raises(ValueError, match="two distinct points"):
        Polyline([(0.0, 0.0), (1e-9, 0.0)])
    assert len(Polyline([(0.0, 0.0), (2e-9, 0.0)]).points) == 2


def test_a_polyline_needs_two_distinct_finite_points() -> None:
    with pytest.raises(ValueError, match="two distinct points"):
        Polyline([(1.0, 1.0), (1.0, 1.0)])
    with pytest.raises(ValueError, match="two distinct points"):
        Polyline([(1.0, 1.0)])
    with pytest.raises(ValueError, match="polyline point 1"):
        Polyline([(0.0, 0.0), (math.nan, 1.0)])


def test_segment_of_clamps_to_the_first_and_last_segment() -> None:
    path = Polyline(CROSSING)  # starts 0, 4, 6, 8
    assert [path.segment_of(s) for s in (-1.0, 0.0, 3.9, 4.0, 5.0, 6.0, 8.0, 11.9, 100.0)] == [
        0, 0, 0, 1, 1, 2, 3, 3, 3]


def test_point_at_along_each_leg_and_clamped_at_the_ends() -> None:
    path = Polyline(ELL)
    assert path.point_at(1.0) == pytest.approx((1.0, 0.0, 0.0))
    assert path.point_at(3.0) == pytest.approx((2.0, 1.0, math.pi / 2.0))
    assert path.point_at(2.0) == pytest.approx((2.0, 0.0, math.pi / 2.0))  # a vertex: the next leg
    assert path.point_at(-1.0) == pytest.approx((0.0, 0.0, 0.0))
    assert path.point_at(10.0) == pytest.approx((2.0, 2.0, math.pi / 2.0))
    assert path.point_at(4.0) == pytest.approx((2.0, 2.0, math.pi / 2.0))


def test_distance_to_a_segment_is_signed_by_the_side() -> None:
    path = Polyline(ELL)
    # 0.5 m east of the first leg (heading north): to the right, positive.
    assert path.project(1.0, 0.5) == Projection(1.0, 0.5, 0, 0.0)
    # 0.25 m west: to the left, negative.
    assert path.project(1.0, -0.25) == Projection(1.0, -0.25, 0, 0.0)
    # On the second leg (heading east), 0.3 m north of it: to the left.
    p = path.project(2.3, 1.5)
    assert (p.s_m, p.distance_m, p.segment) == (pytest.approx(3.5), pytest.approx(-0.3), 1)
    assert p.heading_rad == pytest.approx(math.pi / 2.0)
    # 0.3 m south of it: to the right.
    p = path.project(1.7, 1.5)
    assert (p.s_m, p.distance_m, p.segment) == (pytest.approx(3.5), pytest.approx(0.3), 1)


def test_equal_distances_to_two_legs_keep_the_first() -> None:
    # (1.5, 0.5) is 0.5 m from both legs: the first one found is kept (strictly nearer replaces).
    p = Polyline(ELL).project(1.5, 0.5)
    assert (p.s_m, p.distance_m, p.segment) == (pytest.approx(1.5), pytest.approx(0.5), 0)


def test_distance_before_the_start_and_past_the_end_is_to_the_end_points() -> None:
    path = Polyline(ELL)
    # Behind the start and 0.3 m to the left: the distance to (0, 0), on the left.
    p = path.project(-1.0, -0.3)
    assert (p.s_m, p.distance_m, p.segment) == (0.0, pytest.approx(-math.sqrt(1.09)), 0)
    p = path.project(-1.0, 0.3)
    assert (p.s_m, p.distance_m, p.segment) == (0.0, pytest.approx(math.sqrt(1.09)), 0)
    # Past the end (2, 2), 0.5 m north of the last leg's line: the left, 1.118 m.
    p = path.project(2.5, 3.0)
    assert (p.s_m, p.distance_m, p.segment) == (4.0, pytest.approx(-math.sqrt(1.25)), 1)
    p = path.project(1.5, 3.0)
    assert (p.s_m, p.distance_m, p.segment) == (4.0, pytest.approx(math.sqrt(1.25)), 1)


def test_straight_past_a_right_corner_is_outside_it_on_the_left() -> None:
    # (3, -1): past the vertex (2, 0) along the first leg and beyond it, sqrt(2) from it. Either leg
    # alone would call it to one side only by its own direction; across the mean direction
    # (north-east) it is to the left, the outside of a right turn.
    p = Polyline(ELL).project(3.0, -1.0)
    assert (p.s_m, p.distance_m, p.segment) == (2.0, pytest.approx(-math.sqrt(2.0)), 0)
    # (3, 0.5): nearer the second leg (1 m north of it, at s = 2.5): its left.
    p = Polyline(ELL).project(3.0, 0.5)
    assert (p.s_m, p.distance_m, p.segment) == (2.5, pytest.approx(-1.0), 1)


def test_mirrored_past_a_left_corner_is_outside_it_on_the_right() -> None:
    p = Polyline(LEFT_ELL).project(3.0, 1.0)
    assert (p.s_m, p.distance_m, p.segment) == (2.0, pytest.approx(math.sqrt(2.0)), 0)


def test_behind_a_later_legs_start_the_side_is_across_the_corner_mean() -> None:
    # A window that leaves the first leg out, so the second leg's start (the vertex (2, 0)) is
    # the nearest point: (1, -2) is sqrt(5) from it. The second leg alone (heading east) would
    # put it on the right (it is south of the vertex); across the mean direction (north-east)
    # it is on the left.
    p = Polyline(ELL).project(1.0, -2.0, near_s_m=3.0, window_m=0.5)
    assert (p.segment, p.s_m, p.distance_m) == (1, 2.0, pytest.approx(-math.sqrt(5.0)))
    # Beyond the first leg's end the same point takes the same side.
    p = Polyline(ELL).project(3.0, 1.0, near_s_m=1.0, window_m=0.5)
    assert (p.segment, p.s_m, p.distance_m) == (0, 2.0, pytest.approx(math.sqrt(2.0)))
    # The last leg's end is no inner vertex: past it the leg's own direction gives the side.
    p = Polyline(ELL).project(2.5, 3.0, near_s_m=3.0, window_m=0.5)
    assert (p.segment, p.s_m, p.distance_m) == (1, 4.0, pytest.approx(-math.sqrt(1.25)))


def test_past_an_inner_legs_end_the_side_is_across_that_vertexs_mean() -> None:
    # North 2, east 2, north 2 (a left turn at (2, 2)). Only the second leg in the window:
    # (3, 2.5) is past its end, (1, 0.5) from the vertex (2, 2); the mean of east and north is
    # north-east, and the point is to its left (the third leg alone would say right).
    zig = Polyline([(0.0, 0.0), (2.0, 0.0), (2.0, 2.0), (4.0, 2.0)])
    p = zig.project(3.0, 2.5, near_s_m=3.0, window_m=0.5)
    assert (p.segment, p.s_m, p.distance_m) == (1, 4.0, pytest.approx(-math.sqrt(1.25)))


def test_inside_a_leg_the_side_is_the_legs_own_even_on_a_reversal() -> None:
    # Out 2 m north and back: on the way back (heading south) 0.5 m along it, 0.3 m east of it is
    # to the left. (The mean of the two legs' directions at the turn-back is nothing.)
    back = Polyline([(0.0, 0.0), (2.0, 0.0), (0.0, 0.0)])
    p = back.project(1.5, 0.3, near_s_m=2.5, window_m=0.2)
    assert (p.segment, p.s_m, p.distance_m) == (1, pytest.approx(2.5), pytest.approx(-0.3))


def test_a_turn_of_ten_and_a_half_degrees_is_a_corner_by_default() -> None:
    h = math.radians(10.5)
    path = Polyline([(0.0, 0.0), (1.0, 0.0), (1.0 + math.cos(h), math.sin(h))])
    assert [c.turn_rad for c in path.corners()] == [pytest.approx(h)]
    h = math.radians(9.5)
    assert Polyline([(0.0, 0.0), (1.0, 0.0), (1.0 + math.cos(h), math.sin(h))]).corners() == []


def test_a_window_follows_a_crossing_path_in_order() -> None:
    path = Polyline(CROSSING)
    # (2, 0.1): 0.1 m right of the first leg at s = 2, but on the last leg (s = 9.9) itself.
    everywhere = path.project(2.0, 0.1)
    assert (everywhere.segment, everywhere.s_m) == (3, pytest.approx(9.9))
    assert everywhere.distance_m == pytest.approx(0.0, abs=1e-12)
    assert path.project(2.0, 0.1, near_s_m=2.0) == everywhere  # an infinite window is global
    near_start = path.project(2.0, 0.1, near_s_m=2.0, window_m=1.0)
    assert (near_start.segment, near_start.s_m, near_start.distance_m) == (0, 2.0, pytest.approx(0.1))
    # The window reaches the segments of near - window and near + window, inclusive.
    assert path.project(4.1, 1.0, near_s_m=2.0, window_m=1.9).segment == 0
    assert path.project(4.1, 1.0, near_s_m=2.0, window_m=2.0).segment == 1
    assert path.project(2.0, 0.1, near_s_m=10.0, window_m=1.9).segment == 3
    assert path.project(2.0, 0.1, near_s_m=10.0, window_m=3.9).segment == 3
    # Near the end, the window below: from segment_of(near - window).
    assert path.project(1.0, 0.0, near_s_m=9.0, window_m=3.0).segment == 3
    assert path.project(1.0, 0.0, near_s_m=9.0, window_m=9.0).segment == 0


def test_corners_are_the_turns_of_at_least_the_minimum_signed_clockwise() -> None:
    # North 2, right 90 to east 2, a 5 degree left, then a 45 degree left.
    h5 = math.radians(85.0)
    p2 = (2.0, 2.0)
    p3 = (p2[0] + 2.0 * math.cos(h5), p2[1] + 2.0 * math.sin(h5))
    h50 = math.radians(40.0)
    p4 = (p3[0] + 2.0 * math.cos(h50), p3[1] + 2.0 * math.sin(h50))
    path = Polyline([(0.0, 0.0), (2.0, 0.0), p2, p3, p4])
    corners = path.corners()
    assert len(corners) == 2
    right, left = corners
    assert (right.s_m, right.x_m, right.y_m) == (2.0, 2.0, 0.0)
    assert right.turn_rad == pytest.approx(math.pi / 2.0)
    assert left.s_m == pytest.approx(6.0)
    assert (left.x_m, left.y_m) == p3
    assert left.turn_rad == pytest.approx(math.radians(-45.0))
    # With a smaller minimum the 5 degree turn counts too .
    turns = [c.turn_rad for c in path.corners(math.radians(4.0))]
    assert turns == pytest.approx([math.pi / 2.0, math.radians(-5.0), math.radians(-45.0)])


def test_the_minimum_turn_itself_counts() -> None:
    path = Polyline(ELL)
    turn = path.headings_rad[1] - path.headings_rad[0]
    assert len(path.corners(turn)) == 1
    assert path.corners(math.nextafter(turn, 4.0)) == []
    # A straight-on "corner" is none; a reversal wraps to -pi.
    assert Polyline([(0.0, 0.0), (1.0, 0.0), (2.0, 0.0)]).corners(0.0)[0].turn_rad == 0.0
    back = Polyline([(0.0, 0.0), (1.0, 0.0), (0.0, 0.0)]).corners()
    assert back[0].turn_rad == pytest.approx(-math.pi)


def test_a_left_turn_wraps_across_north() -> None:
    # West-north-west then north-north-east... heading 170 deg then -170 deg: a 20 degree right turn.
    a = math.radians(170.0)
    b = math.radians(-170.0)
    p1 = (math.cos(a), math.sin(a))
    p2 = (p1[0] + math.cos(b), p1[1] + math.sin(b))
    corner = Polyline([(0.0, 0.0), p1, p2]).corners()[0]
    assert corner.turn_rad == pytest.approx(math.radians(20.0))


def test_path_tracker_searches_globally_first_then_in_its_window() -> None:
    tracker = PathTracker(Polyline(CROSSING), window_m=1.0)
    assert tracker.s_m is None
    first = tracker.project(1.0, 0.05)
    assert (first.segment, first.s_m) == (0, pytest.approx(1.0))
    assert tracker.s_m == pytest.approx(1.0)
    # At the crossing, followed in order: the first leg, not the last.
    second = tracker.project(2.0, 0.1)
    assert (second.segment, second.s_m, second.distance_m) == (0, pytest.approx(2.0), pytest.approx(0.1))
    assert tracker.s_m == pytest.approx(2.0)
    # A fresh tracker without a window would take the last leg.
    assert PathTracker(Polyline(CROSSING), window_m=math.inf).project(2.0, 0.1).segment == 3


def test_default_window_and_corner_zone() -> None:
    tracker = PathTracker(Polyline(CROSSING))
    assert (tracker.window_m, tracker.corner_zone_m) == (3.0, 1.5)
    tracker.project(1.0, 0.0)
    # Window 3 about s = 1: segments 0..1 only, so the last leg (s = 9.9) is not found.
    assert tracker.project(2.0, 0.1).segment == 0
    assert [c.s_m for c in tracker.corners] == [4.0, 6.0, 8.0]


def test_corner_overshoot_outside_a_right_turn() -> None:
    tracker = PathTracker(Polyline(ELL))
    outside = tracker.project(3.0, -1.0)
    assert tracker.corner_overshoot_m(outside) == (0, pytest.approx(math.sqrt(2.0)))
    # Inside the turn: zero.
    assert tracker.corner_overshoot_m(Projection(1.5, 0.5, 0, 0.0)) == (0, 0.0)
    # The zone is 1.5 m of arc length either side of the corner at s = 2, edges included.
    assert tracker.corner_overshoot_m(Projection(0.5, -0.2, 0, 0.0)) == (0, pytest.approx(0.2))
    assert tracker.corner_overshoot_m(Projection(3.5, -0.2, 1, 0.0)) == (0, pytest.approx(0.2))
    assert tracker.corner_overshoot_m(Projection(0.49, -0.2, 0, 0.0)) is None
    assert tracker.corner_overshoot_m(Projection(3.51, -0.2, 1, 0.0)) is None


def test_corner_overshoot_outside_a_left_turn_is_to_the_right() -> None:
    tracker = PathTracker(Polyline(LEFT_ELL), corner_zone_m=0.5)
    assert tracker.corner_overshoot_m(Projection(2.0, 0.3, 0, 0.0)) == (0, pytest.approx(0.3))
    assert tracker.corner_overshoot_m(Projection(2.0, -0.3, 0, 0.0)) == (0, 0.0)
    assert tracker.corner_overshoot_m(Projection(1.4, 0.3, 0, 0.0)) is None


def test_corner_overshoot_names_the_corner_it_is_near() -> None:
    tracker = PathTracker(Polyline(CROSSING), corner_zone_m=0.5)  # right turns at 4, 6 and 8
    assert tracker.corner_overshoot_m(Projection(6.2, -0.4, 2, 0.0)) == (1, pytest.approx(0.4))
    assert tracker.corner_overshoot_m(Projection(8.1, -0.25, 3, 0.0)) == (2, pytest.approx(0.25))
    assert tracker.corner_overshoot_m(Projection(5.0, -0.4, 1, 0.0)) is None


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_point_that_is_not_finite_has_no_closest_point(bad: float) -> None:
    line = Polyline([(0.0, 0.0), (1.0, 0.0), (1.0, 1.0)])
    with pytest.raises(NonFiniteInputError, match=r"project: non-finite input x="):
        line.project(bad, 0.5)
    with pytest.raises(NonFiniteInputError, match=r"project: non-finite input y="):
        line.project(0.5, bad)


def test_a_finite_point_too_far_to_square_its_distance_is_refused_by_name() -> None:
    line = Polyline([(0.0, 0.0), (1.0, 0.0), (1.0, 1.0)])
    assert line.project(1e150, 0.0).distance_m == pytest.approx(-(1e150 - 1.0))  # squares to 1e300: fine
    with pytest.raises(ValueError, match=r"project: the point \(1e\+200, 0\) is too far from the path"):
        line.project(1e200, 0.0)


def test_a_window_without_a_point_to_centre_it_on_searches_the_whole_path() -> None:
    # Far along a U, near its last leg: with no near_s_m the window is ignored (the whole path).
    u = Polyline([(0.0, 0.0), (10.0, 0.0), (10.0, 1.0), (0.0, 1.0)])
    projection = u.project(1.0, 1.1, window_m=1.0)
    assert projection.segment == 2 and projection.s_m == pytest.approx(10.0 + 1.0 + 9.0)
    assert projection.distance_m == pytest.approx(u.project(1.0, 1.1).distance_m)
