"""Each corner's zone of the path metrics stops short of its neighbours, so corners are judged apart."""

from __future__ import annotations

import pytest

from service.tracking.geometry import PathTracker, Polyline

#: Corners 2 m apart (s = 4 and s = 6) on legs of 4, 2 and 4 m.
U_TURN = Polyline([(0.0, 0.0), (4.0, 0.0), (4.0, 2.0), (0.0, 2.0)])


def test_a_corners_zone_reaches_at_most_0_45_of_the_way_to_the_next_corner() -> None:
    tracker = PathTracker(U_TURN)
    assert [c.s_m for c in tracker.corners] == [4.0, 6.0]
    assert tracker.zones == [pytest.approx((4.0 - 1.5, 4.0 + 0.9)), pytest.approx((6.0 - 0.9, 6.0 + 1.5))]
    # Between them, 0.2 m that belongs to neither: a point there is near no corner (the rover
    # comes along the first leg: the tracker follows it in order).
    assert tracker.corner_overshoot_m(tracker.project(3.5, 0.0)) == (0, 0.0)
    between = tracker.project(4.0, 1.0)
    assert between.s_m == pytest.approx(5.0) and tracker.corner_overshoot_m(between) is None
    near_first = tracker.project(4.0, 0.8)
    assert tracker.corner_overshoot_m(near_first) == (0, 0.0)


def test_far_apart_corners_keep_the_full_zone() -> None:
    tracker = PathTracker(Polyline([(0.0, 0.0), (10.0, 0.0), (10.0, 10.0), (20.0, 10.0)]), corner_zone_m=1.5)
    assert tracker.zones == [pytest.approx((8.5, 11.5)), pytest.approx((18.5, 21.5))]
