"""The planned speed looked up over the pieces within reach equals the minimum over all of them."""

from __future__ import annotations

import math
import random

import pytest

from service.config import PLANNED_PROFILE_MAX_POINTS, RoverConfig, WaypointReference, build_waypoint_path
from service.tracking.limits import RoverLimits
from service.tracking.paths import PlannedWaypointPath
from service.tracking.speed_profile import ProfileLimits, planned_speed_mps

ROVER = RoverLimits(max_speed_mps=1.2, max_turn_rate_radps=2.5, max_wheel_speed_radps=15.0, max_accel_mps2=2.0,
                    max_ang_accel_radps2=6.0, wheel_radius_m=0.1, track_width_m=0.5)


@pytest.mark.parametrize("lag_s", [0.0, 0.4])
def test_the_windowed_planned_speed_is_the_full_minimum_everywhere(lag_s: float) -> None:
    rng = random.Random(7)
    points, x, y, heading = [(0.0, 0.0)], 0.0, 0.0, 0.0
    for _ in range(60):  # legs of 0.3-4 m, turns of up to 150 degrees either way
        heading += rng.uniform(-2.6, 2.6)
        length = rng.uniform(0.3, 4.0)
        x, y = x + length * math.cos(heading), y + length * math.sin(heading)
        points.append((x, y))
    path = PlannedWaypointPath(points, 1.0, 0.5, ProfileLimits.from_rover(ROVER, 1.0, lag_s, 0.04))
    steps = 4000
    for i in range(steps + 1):
        s_m = path.smooth_length_m * i / steps
        full = planned_speed_mps(s_m, path.pieces, path.caps_mps, path.smooth_length_m, path.limits)
        assert path.planned_speed(s_m) == full, s_m


def test_a_planned_path_of_one_point_more_than_the_limit_is_refused_naming_it() -> None:
    config = WaypointReference.model_validate({"kind": "waypoints", "points": [[0.0, 0.0], [1.0, 0.0]]})
    zigzag = [(0.5 * i, 0.3 * (i % 2)) for i in range(PLANNED_PROFILE_MAX_POINTS + 1)]
    with pytest.raises(ValueError, match=rf"at most {PLANNED_PROFILE_MAX_POINTS} points, got "
                                         rf"{PLANNED_PROFILE_MAX_POINTS + 1}"):
        build_waypoint_path(zigzag, config, RoverConfig())
