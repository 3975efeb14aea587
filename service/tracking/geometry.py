"""Plane geometry of a path: a polyline, the rover's distance to it, and its corners.

Used by the metrics (cross-track error against the path itself, not against the
moving desired point), by the path-following baselines (pure pursuit, Stanley)
and by the speed profile. Pure, no I/O.

Signs follow local NED: a positive signed distance is to the right of the
direction of travel, a positive turn is clockwise (to the right), like ``w``.
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

from service.tracking.types import require_finite, wrap_angle_rad


@dataclass(slots=True)
class Projection:
    """The closest point of a path to a point. (Made every control step: not frozen, which would
    cost three times as much to construct; treat it as immutable.)"""

    #: Arc length of the closest point.
    s_m: float
    #: Signed distance to the path: positive to the right of the direction of travel.
    distance_m: float
    segment: int
    #: Heading of that segment.
    heading_rad: float


@dataclass(frozen=True, slots=True)
class Corner:
    """A vertex of a polyline where the direction turns."""

    s_m: float
    #: The heading change, positive clockwise (a right turn in NED).
    turn_rad: float
    x_m: float
    y_m: float


class Polyline:
    """A polyline by its vertices (repeated vertices dropped), with arc length along it."""

    def __init__(self, points: Sequence[tuple[float, float]]) -> None:
        for index, (x, y) in enumerate(points):
            require_finite(f"polyline point {index}", "x_m y_m", x, y)
        distinct = [(float(p[0]), float(p[1])) for i, p in enumerate(points)
                    if i == 0 or math.dist(p, points[i - 1]) > 1e-9]
        if len(distinct) < 2:
            raise ValueError("a polyline needs two distinct points")
        self.points = distinct
        self.lengths_m = [math.dist(a, b) for a, b in itertools.pairwise(distinct)]
        self.starts_m = list(itertools.accumulate([0.0, *self.lengths_m[:-1]]))
        self.headings_rad = [math.atan2(b[1] - a[1], b[0] - a[0]) for a, b in itertools.pairwise(distinct)]
        self.length_m = sum(self.lengths_m)
        #: Per segment: start, unit direction (of its heading), length and arc length at its start, for project().
        self._segments = [(a[0], a[1], math.cos(h), math.sin(h), length, start) for a, h, length, start
                          in zip(distinct, self.headings_rad, self.lengths_m, self.starts_m, strict=False)]

    def segment_of(self, s_m: float) -> int:
        return min(max(bisect.bisect_right(self.starts_m, s_m) - 1, 0), len(self.lengths_m) - 1)

    def point_at(self, s_m: float) -> tuple[float, float, float]:
        """``(x, y, heading)`` at arc length ``s_m`` (clamped to the path)."""
        s_m = min(max(s_m, 0.0), self.length_m)
        index = self.segment_of(s_m)
        (ax, ay), heading = self.points[index], self.headings_rad[index]
        along = min(s_m - self.starts_m[index], self.lengths_m[index])
        return ax + along * math.cos(heading), ay + along * math.sin(heading), heading

    def project(self, x_m: float, y_m: float, near_s_m: float | None = None, window_m: float = math.inf,
                behind_m: float | None = None) -> Projection:
        """The closest point of the path to ``(x, y)``; only among the segments within
        ``window_m`` of arc length ahead of ``near_s_m`` and ``behind_m`` (default: ``window_m``)
        behind it, when given (a path that crosses itself is then followed in order)."""
        top = len(self.lengths_m) - 1
        first, last = 0, top
        if near_s_m is not None and math.isfinite(window_m):  # (segment_of, inlined: this runs every step)
            starts = self.starts_m
            back_m = window_m if behind_m is None else behind_m
            first = min(max(bisect.bisect_right(starts, near_s_m - back_m) - 1, 0), top)
            last = min(max(bisect.bisect_right(starts, near_s_m + window_m) - 1, 0), top)
        best_sq = math.inf
        best_index, best_along, best_dx, best_dy = -1, 0.0, 0.0, 0.0
        segments = self._segments
        for index in range(first, last + 1):
            ax, ay, ux, uy, length, _ = segments[index]
            along = (x_m - ax) * ux + (y_m - ay) * uy
            along = 0.0 if along < 0.0 else length if along > length else along
            dx, dy = x_m - ax - along * ux, y_m - ay - along * uy
            distance_sq = dx * dx + dy * dy
            if distance_sq < best_sq:
                best_sq, best_index, best_along, best_dx, best_dy = distance_sq, index, along, dx, dy
        if best_index < 0:  # no distance below infinity: a point not finite, or too far to square its distance
            require_finite("project", "x y", x_m, y_m)
            raise ValueError(f"project: the point ({x_m:g}, {y_m:g}) is too far from the path to measure "
                             "(its squared distance overflows)")
        _, _, ux, uy, length, start = segments[best_index]
        # At an inner vertex the side is taken across the mean of the two legs' directions
        # (either leg alone calls a point straight past the corner neither side).
        vertex = (best_index + 1 if best_along >= length and best_index + 1 < len(self.lengths_m)
                  else best_index if best_along <= 0.0 and best_index > 0 else None)
        sx, sy = ux, uy
        if vertex is not None:
            h_in, h_out = self.headings_rad[vertex - 1], self.headings_rad[vertex]
            sx, sy = math.cos(h_in) + math.cos(h_out), math.sin(h_in) + math.sin(h_out)
        side = sx * best_dy - sy * best_dx
        sign = 1.0 if side >= 0.0 else -1.0
        return Projection(start + best_along, sign * math.sqrt(best_sq), best_index, self.headings_rad[best_index])

    def corners(self, min_turn_rad: float = math.radians(10.0)) -> list[Corner]:
        """The vertices where the heading turns by at least ``min_turn_rad``."""
        found = []
        for index in range(1, len(self.headings_rad)):
            turn = wrap_angle_rad(self.headings_rad[index] - self.headings_rad[index - 1])
            if abs(turn) >= min_turn_rad:
                x, y = self.points[index]
                found.append(Corner(self.starts_m[index], turn, x, y))
        return found


#: How far behind the last closest point the search of :class:`PathTracker` begins: a closest point
#: at a vertex keeps both its segments (the one before it too; the arc lengths of a vertex from its
#: two segments may differ in the last bits).
VERTEX_M = 1e-6


class PathTracker:
    """The rover's closest point on a polyline followed step by step, in order: searched from the
    segment of the last one (from the path's start at first) to ``window_m`` of arc length ahead
    of it, as the reference follows the rover (a path that folds back or crosses itself, or a
    trajectory that laps its own curve, is measured where the rover is along it, not on a
    neighbouring branch). And the figures of how it keeps to it:
    the signed cross-track error, and the overshoot past each corner (how far outside the
    turn the rover gets while its closest point is within ``corner_zone_m`` of the corner).
    A corner's zone reaches at most :data:`ZONE_SHARE` of the way to the next corner on either
    side, so that two corners' zones never meet: what happens about each is told apart."""

    #: The share of the way to a neighbouring corner that a corner's zone may take.
    ZONE_SHARE = 0.45

    def __init__(self, path: Polyline, window_m: float = 3.0, corner_zone_m: float = 1.5) -> None:
        self.path = path
        self.window_m = window_m
        self.corner_zone_m = corner_zone_m
        self.corners = path.corners()
        #: Per corner, its zone ``(s_from, s_to)`` in arc length.
        self.zones: list[tuple[float, float]] = []
        for index, corner in enumerate(self.corners):
            before = corner.s_m - self.corners[index - 1].s_m if index > 0 else math.inf
            after = self.corners[index + 1].s_m - corner.s_m if index + 1 < len(self.corners) else math.inf
            self.zones.append((corner.s_m - min(corner_zone_m, self.ZONE_SHARE * before),
                               corner.s_m + min(corner_zone_m, self.ZONE_SHARE * after)))
        self.s_m: float | None = None

    def project(self, x_m: float, y_m: float) -> Projection:
        projection = self.path.project(x_m, y_m, 0.0 if self.s_m is None else self.s_m, self.window_m, VERTEX_M)
        self.s_m = projection.s_m
        return projection

    def corner_overshoot_m(self, projection: Projection) -> tuple[int, float] | None:
        """``(corner index, distance outside its turn)`` when the closest point is near a corner."""
        for index, (corner, (s_from, s_to)) in enumerate(zip(self.corners, self.zones, strict=True)):
            if s_from <= projection.s_m <= s_to:
                outside = -math.copysign(1.0, corner.turn_rad) * projection.distance_m
                return index, max(outside, 0.0)
        return None
