"""The path metrics follow the rover along its path in order: a path that folds back on itself,
or a trajectory that laps its own curve, is measured where the rover is along it.

Before, the closest point was searched within a window on both sides of the last one (after a
first search of the whole path), so it could step onto a neighbouring branch that passes close by
and stay there: a rover 0.17 m from every point of a hairpin path was reported 5.08 m off it, and
the shipped figure-eight (two laps of one curve) 3.79 m off where it never was more than 0.71."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.scenarios import shipped_scenario
from service.tracking.batch import BatchPathDistance
from service.tracking.geometry import PathTracker, Polyline
from service.tracking.paths import reference_path
from sim.scenario import run_scenario

#: Up 3.3 m, back down 1.5 m beside the way up (the legs diverge by 6 degrees), then on.
HAIRPIN = Polyline([(0.0, 0.0), (-0.771, 3.219), (-0.672, 1.763), (-0.306, 1.524), (2.074, 0.966),
                    (1.307, -4.904)])


def nearest_m(path: Polyline, x: float, y: float) -> float:
    """The distance to the nearest point of the whole path, by brute force over its segments."""
    best = math.inf
    for (ax, ay), (bx, by) in zip(path.points, path.points[1:], strict=False):
        dx, dy = bx - ax, by - ay
        t = min(max(((x - ax) * dx + (y - ay) * dy) / (dx * dx + dy * dy), 0.0), 1.0)
        best = min(best, math.hypot(x - ax - t * dx, y - ay - t * dy))
    return best


def walk_along(path: Polyline, offset_m: float, step_m: float = 0.01) -> list[tuple[float, float]]:
    """Points along the path, ``offset_m`` to the left of it, every ``step_m`` of arc length."""
    points = []
    for k in range(int(path.length_m / step_m) + 1):
        x, y, heading = path.point_at(k * step_m)
        points.append((x - offset_m * math.sin(heading), y + offset_m * math.cos(heading)))
    return points


@pytest.mark.parametrize("offset_m", [-0.15, 0.15])
def test_a_rover_beside_a_hairpin_is_measured_on_its_own_leg(offset_m: float) -> None:
    """On the way back down, the leg up passes within 0.4 m: the tracker stays on the leg the
    rover is on, its arc length never falls back, and the distance is the offset."""
    tracker = PathTracker(HAIRPIN)
    walk = walk_along(HAIRPIN, offset_m)
    s_before = 0.0
    for x, y in walk:
        projection = tracker.project(x, y)
        assert projection.s_m >= s_before - 0.3, (x, y)  # back only within a segment (at a corner)
        s_before = projection.s_m
        # Never more than the offset (at the inside of a corner, a point is nearer than that).
        assert abs(projection.distance_m) <= abs(offset_m) + 1e-9, (x, y, projection)
    assert s_before == pytest.approx(HAIRPIN.length_m, abs=0.02)


def test_the_batch_measures_the_hairpin_as_the_tracker_does() -> None:
    walks = [walk_along(HAIRPIN, offset) for offset in (-0.15, -0.05, 0.05, 0.15)]
    distance = BatchPathDistance(HAIRPIN, len(walks))
    trackers = [PathTracker(HAIRPIN) for _ in walks]
    for k in range(len(walks[0])):
        xs, ys = np.array([w[k][0] for w in walks]), np.array([w[k][1] for w in walks])
        got = distance.distance(xs, ys)
        want = [abs(t.project(x, y).distance_m) for t, x, y in zip(trackers, xs, ys, strict=True)]
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_the_figure_eight_is_measured_where_the_rover_is_on_either_lap() -> None:
    """Two laps of one curve, the rover starting 0.71 m from the curve's start (on another branch
    of it): at first it is measured from the start, where it should be; once it has joined the
    curve (5 s), on both laps, no farther from the curve than from its desired point (a point of
    the curve; the polyline of the curve's chords is within a millimetre of it)."""
    result = run_scenario(shipped_scenario("realistic-figure-eight"))
    path = reference_path(shipped_scenario("realistic-figure-eight").reference)
    assert path is not None
    first = result.steps[0]
    assert first.path_cross_track_m is not None
    assert abs(first.path_cross_track_m) == pytest.approx(math.hypot(0.5, 0.5), abs=1e-3)
    assert nearest_m(path, first.pose.x_m, first.pose.y_m) < 0.02  # the branch it starts on
    joined = [step for step in result.steps if step.t_s > 5.0 and step.path_cross_track_m is not None]
    assert joined[-1].t_s > 55.0  # the second lap too
    beyond = [abs(step.path_cross_track_m)
              - math.dist((step.pose.x_m, step.pose.y_m), (step.desired.x_m, step.desired.y_m)) for step in joined]
    assert max(beyond) < 1e-3
    assert result.metrics["path_cross_track_max_m"] == abs(first.path_cross_track_m)
