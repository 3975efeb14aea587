"""Two corners a rover cannot both make on the leg between them are refused, naming the leg.

A rover with a turning radius (a car) cannot shrink a corner's curve into its half of a shared
leg; where the two curves need more of the leg than it has, the second would begin behind the end
of the first, and the planned posture would jump back along the leg. Every plan is either
continuous or refused with the leg named."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from service.config import ConfigError, DaemonConfig, parse_model
from service.tracking.limits import RoverLimits
from service.tracking.paths import PlannedWaypointPath
from service.tracking.speed_profile import ProfileLimits

CAR = RoverLimits(max_speed_mps=1.0, max_turn_rate_radps=1.5, max_wheel_speed_radps=15.0, max_accel_mps2=1.0,
                  max_ang_accel_radps2=3.0, wheel_radius_m=0.1, track_width_m=0.5, min_turn_radius_m=0.9)
SKID = RoverLimits(max_speed_mps=1.0, max_turn_rate_radps=1.5, max_wheel_speed_radps=15.0, max_accel_mps2=1.0,
                   max_ang_accel_radps2=3.0, wheel_radius_m=0.1, track_width_m=0.5)


def profile(rover: RoverLimits, tolerance_m: float = 0.1) -> ProfileLimits:
    return ProfileLimits.from_rover(rover, 1.0, actuator_lag_s=0.1, corner_tolerance_m=tolerance_m)


def zigzag(leg_m: float, turn_deg: float = 135.0) -> list[tuple[float, float]]:
    """8 m, a turn of ``turn_deg``, ``leg_m``, the same turn back, 8 m."""
    a = math.radians(turn_deg)
    bx, by = 8.0 + leg_m * math.cos(a), leg_m * math.sin(a)
    return [(0.0, 0.0), (8.0, 0.0), (bx, by), (bx + 8.0, by)]


def largest_jump_m(path: PlannedWaypointPath) -> float:
    """The largest distance between a piece's end and the next piece's start (0 where continuous)."""
    jumps = [0.0]
    for before, after in zip(path.pieces, path.pieces[1:], strict=False):
        end = before.pose_at(before.s_end_m - before.s_start_m)
        jumps.append(math.dist(end[:2], after.pose_at(0.0)[:2]))
    return max(jumps)


def needed_m(message: str) -> float:
    found = re.search(r"need ([0-9.]+) m of it", message)
    assert found, message
    return float(found.group(1))


def test_a_leg_too_short_for_two_limit_corners_is_refused_naming_it() -> None:
    with pytest.raises(ValueError) as info:
        PlannedWaypointPath(zigzag(5.0), 1.0, 0.5, profile(CAR))
    message = str(info.value)
    assert "the leg from (8.00, 0.00) to (4.46, 3.54) m is 5.00 m long" in message
    assert "(+135 and -135 deg)" in message
    assert "radius 1.12 m, from rover.min_turn_radius_m" in message  # 0.9 m over the planning margin 0.8
    need = needed_m(message)
    assert f"lengthen the leg by {need - 5.0:.2f} m" in message
    assert 5.0 < need < 8.0


def test_the_length_named_is_the_threshold() -> None:
    with pytest.raises(ValueError) as info:
        PlannedWaypointPath(zigzag(5.0), 1.0, 0.5, profile(CAR))
    need = needed_m(str(info.value))
    with pytest.raises(ValueError, match=r"lengthen the leg by 0\.0[0-9] m"):
        PlannedWaypointPath(zigzag(need - 0.05), 1.0, 0.5, profile(CAR))
    fits = PlannedWaypointPath(zigzag(need + 0.02), 1.0, 0.5, profile(CAR))
    assert largest_jump_m(fits) < 1e-3  # the curves are sampled every few mm: their ends land well within 1 mm


def test_before_the_refusal_the_plan_jumped_back_by_the_overlap() -> None:
    """What the refusal prevents: the same corners joined as planned, without the check, leave a
    gap equal to the overlap the message names."""
    from service.tracking import speed_profile

    with pytest.raises(ValueError) as info:
        PlannedWaypointPath(zigzag(5.0), 1.0, 0.5, profile(CAR))
    overlap_m = needed_m(str(info.value)) - 5.0
    original = speed_profile.refuse_overlapping_corners
    try:
        speed_profile.refuse_overlapping_corners = lambda *args: None  # type: ignore[assignment]
        unchecked = PlannedWaypointPath(zigzag(5.0), 1.0, 0.5, profile(CAR))
    finally:
        speed_profile.refuse_overlapping_corners = original
    assert largest_jump_m(unchecked) == pytest.approx(overlap_m, abs=0.006)


@pytest.mark.parametrize("seed", range(6))
def test_every_random_plan_is_continuous_or_refused(seed: int) -> None:
    """Random polylines (turns up to 170 degrees, legs 0.5-8 m) on a car and on a skid-steer
    rover: a plan is continuous, or (the car only) refused naming a leg."""
    rng = np.random.default_rng(seed)
    refused = planned = 0
    for _ in range(6):
        heading, x, y, points = 0.0, 0.0, 0.0, [(0.0, 0.0)]
        for _ in range(4):
            leg = float(rng.uniform(0.5, 8.0))
            x, y = x + leg * math.cos(heading), y + leg * math.sin(heading)
            points.append((x, y))
            heading += math.radians(float(rng.uniform(-170.0, 170.0)))
        for rover in (CAR, SKID):
            try:
                path = PlannedWaypointPath(points, 1.0, 0.5, profile(rover, float(rng.choice([0.05, 0.1, 0.2]))))
            except ValueError as exc:
                assert rover is CAR, exc
                assert "lengthen the leg by" in str(exc)
                refused += 1
                continue
            planned += 1
            assert largest_jump_m(path) < 1e-3, points
    assert planned > 0


def test_the_daemon_refuses_such_a_path_before_any_device_is_touched(tmp_path: Path) -> None:
    from service.wiring import preflight
    from tests.daemon_harness import merge, straight_config

    data = merge(straight_config(), {
        "rover": {"min_turn_radius_m": 0.9, "limits": {"max_speed_mps": 1.0, "max_turn_rate_radps": 1.5,
                                                       "max_wheel_speed_mps": 1.2, "max_accel_mps2": 0.8,
                                                       "max_ang_accel_radps2": 2.0}},
        "control": {"path": {"kind": "waypoints", "points": [list(p) for p in zigzag(3.0)], "profile": "planned"}},
    })
    config = parse_model(DaemonConfig, data, "car.yaml")
    with pytest.raises(ConfigError, match=r"^car\.yaml: control\.path: the leg from .* lengthen the leg by"):
        preflight(config, tmp_path, "car.yaml")


def test_an_overlap_within_a_micrometre_is_rounding_and_accepted() -> None:
    """The check's own tolerance, on the function alone: the curves' tangents may need up to 1e-6 m
    more than the leg (rounding); more is refused."""
    from service.tracking.geometry import Polyline
    from service.tracking.speed_profile import refuse_overlapping_corners

    polyline = Polyline([(0.0, 0.0), (4.0, 0.0), (4.0, 2.0), (8.0, 2.0)])
    leg_m = polyline.lengths_m[1]
    turns = [math.pi / 2, -math.pi / 2]
    limits = profile(CAR)
    refuse_overlapping_corners(polyline, turns, [0.0, leg_m + 1e-6], 1, limits)  # exactly at the tolerance
    refuse_overlapping_corners(polyline, turns, [1.0, leg_m - 1.0 + 0.5e-6], 1, limits)
    with pytest.raises(ValueError, match=r"is 2\.00 m long"):
        refuse_overlapping_corners(polyline, turns, [1.0, leg_m - 1.0 + 2e-6], 1, limits)


def test_a_corner_curve_starts_within_the_room_it_was_given() -> None:
    """The bisection judges each candidate curve sampled as finely as the one it returns: a small
    turn's start moved by up to 5 mm between 200 samples and the final 800, past its room."""
    from service.tracking.speed_profile import corner_piece

    for degrees in (0.3, 1.0, 3.0, 10.0, 45.0, 90.0, 135.0):
        for room_m in (0.5, 1.998, 4.0):
            _, start_m, *_ = corner_piece(math.radians(degrees), room_m, profile(SKID, 0.04))
            assert start_m <= room_m, (degrees, room_m, start_m)


@pytest.mark.parametrize("seed", range(4))
def test_a_path_with_small_kinks_is_planned_not_refused(seed: int) -> None:
    """Surveyed or recorded waypoints along a line kink by a degree or less; two such corners on a
    4 m leg were refused as overlapping ("lengthen the leg by 0.01 m", which could not help)."""
    rng = np.random.default_rng(seed)
    lane_shift = [(0.0, 0.0), (10.0, 0.0), (14.0, 0.07), (24.0, 0.07)]
    noisy = [(4.0 * i, float(rng.normal(0.0, 0.02))) for i in range(12)]
    for points in (lane_shift, noisy):
        path = PlannedWaypointPath(points, 1.0, 0.5, profile(SKID, 0.04))
        assert largest_jump_m(path) < 1e-3, points


def starts_at_m(path: PlannedWaypointPath, point: tuple[float, float]) -> float:
    """How far the plan's first posture is from ``point`` (the polyline's start)."""
    return math.dist(path.pieces[0].pose_at(0.0)[:2], point)


@pytest.mark.parametrize("rover", [SKID, CAR], ids=["skid", "car"])
def test_a_path_that_turns_straight_back_is_refused_naming_the_point(rover: RoverLimits) -> None:
    """Out and back along the same line: no corner curve ends on the leg it came along. The fit's
    start was some 1e13 m behind the path's (or NaN), and the daemon took the path for finished."""
    for points, where in (([(0.0, 0.0), (5.0, 0.0), (0.0, 0.0)], "(5.00, 0.00)"),
                          ([(0.0, 0.0), (6.0, 0.0), (6.0, 6.0), (6.0, 1.0), (12.0, 1.0)], "(6.00, 6.00)")):
        with pytest.raises(ValueError, match=re.escape(f"the path turns straight back at {where} m (-180 deg)")):
            PlannedWaypointPath(points, 1.0, 0.5, profile(rover))


def test_a_car_corner_that_needs_more_than_an_end_leg_is_refused_naming_it() -> None:
    """A car's 170-degree turn 5 m from the start: its curve began 13 m before the corner, 8 m behind
    the path's start, and the plan started there. Refused with the leg and what it needs."""
    a = math.radians(170.0)
    short = [(0.0, 0.0), (5.0, 0.0), (5.0 + 20.0 * math.cos(a), 20.0 * math.sin(a))]
    with pytest.raises(ValueError) as info:
        PlannedWaypointPath(short, 1.0, 0.5, profile(CAR))
    message = str(info.value)
    assert "the leg from (0.00, 0.00) to (5.00, 0.00) m is 5.00 m long, but the turn at its end (+170 deg) needs" \
        in message
    found = re.search(r"needs ([0-9.]+) m of it", message)
    assert found and 10.0 < float(found.group(1)) < 16.0, message
    reversed_short = list(reversed(short))  # the same corner 5 m before the end
    with pytest.raises(ValueError, match=r"to \(0\.00, 0\.00\) m is 5\.00 m long, but the turn at its start"):
        PlannedWaypointPath(reversed_short, 1.0, 0.5, profile(CAR))
    long_enough = [(-12.0, 0.0), *short[1:]]
    fits = PlannedWaypointPath(long_enough, 1.0, 0.5, profile(CAR))
    assert starts_at_m(fits, (-12.0, 0.0)) < 1e-6 and largest_jump_m(fits) < 1e-3


def test_the_daemon_refuses_an_out_and_back_path_before_any_device_is_touched(tmp_path: Path) -> None:
    from service.wiring import preflight
    from tests.daemon_harness import merge, straight_config

    data = merge(straight_config(), {"control": {"path": {"kind": "waypoints", "points": [[0, 0], [3, 0], [0, 0]],
                                                          "profile": "planned"}}})
    config = parse_model(DaemonConfig, data, "rover.yaml")
    with pytest.raises(ConfigError, match=r"^rover\.yaml: control\.path: the path turns straight back at \(3\.00, 0"):
        preflight(config, tmp_path, "rover.yaml")
    paper = merge(data, {"control": {"path": {"profile": "paper"}}})
    assert preflight(parse_model(DaemonConfig, paper, "rover.yaml"), tmp_path, "rover.yaml") is not None
