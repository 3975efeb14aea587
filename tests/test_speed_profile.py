"""The planned reference, the path geometry and metrics, and the baselines."""

from __future__ import annotations

import itertools
import math

import pytest

from service.config import ControllerConfig
from service.tracking.geometry import PathTracker, Polyline
from service.tracking.limits import RoverLimits
from service.tracking.metrics import tracking_metrics
from service.tracking.paths import PlannedWaypointPath, WaypointPath
from service.tracking.speed_profile import (
    ProfileLimits,
    braking_speed_mps,
    corner_piece,
    corner_speed_mps,
    lead_factor,
    smoothed_pieces,
)
from service.tracking.types import Pose2D
from sim.plant import PlantParams
from sim.scenario import Scenario, run_scenario

LIMITS = RoverLimits(max_speed_mps=1.2, max_turn_rate_radps=2.5, max_wheel_speed_radps=15.0, max_accel_mps2=2.0,
                     max_ang_accel_radps2=6.0, wheel_radius_m=0.1, track_width_m=0.5)
CORNER = [(0.0, 0.0), (4.0, 0.0), (4.0, 4.0)]


def profile(lag_s: float = 0.0, tolerance_m: float = 0.05) -> ProfileLimits:
    return ProfileLimits.from_rover(LIMITS, 1.0, actuator_lag_s=lag_s, corner_tolerance_m=tolerance_m)


def test_signed_distance_is_positive_to_the_right_and_corners_have_their_turn() -> None:
    path = Polyline(CORNER)
    # Heading north (x) along the first leg, east (+y) is to the right in NED.
    assert path.project(2.0, 0.3).distance_m == pytest.approx(0.3)
    assert path.project(2.0, -0.3).distance_m == pytest.approx(-0.3)
    (corner,) = path.corners()
    assert corner.turn_rad == pytest.approx(math.pi / 2) and corner.s_m == pytest.approx(4.0)


def test_corner_overshoot_is_the_distance_outside_the_turn() -> None:
    tracker = PathTracker(Polyline(CORNER))
    # Past the corner along the first leg's direction: outside a right turn, 0.3 m.
    projection = tracker.project(4.3, 0.0)
    assert tracker.corner_overshoot_m(projection) == (0, pytest.approx(0.3))
    # Cutting the corner is inside it: no overshoot.
    assert tracker.corner_overshoot_m(tracker.project(3.8, 0.2))[1] == 0.0  # type: ignore[index]


@pytest.mark.parametrize("turn_deg", [30.0, 90.0, 135.0])
def test_a_corner_curve_keeps_within_its_tolerance_and_meets_both_legs(turn_deg: float) -> None:
    turn = math.radians(turn_deg)
    kappa, T, speed, xs, ys, thetas, kappas, _ = corner_piece(turn, 1.5, profile())
    assert T <= 1.5
    assert thetas[-1] == pytest.approx(turn, abs=1e-3)
    assert kappas[0] == 0.0 and kappas[-1] == pytest.approx(0.0, abs=1e-6)
    # The farthest it passes from the vertex (T along the x axis) is the tolerance.
    assert min(math.hypot(x - T, y) for x, y in zip(xs, ys, strict=True)) <= 0.05 + 1e-3
    # Tighter corners are taken slower.
    assert speed == pytest.approx(corner_speed_mps(kappa, profile()))


def test_sharper_corners_are_planned_slower() -> None:
    speeds = [corner_piece(math.radians(d), 1.5, profile())[2] for d in (30.0, 90.0, 135.0)]
    assert speeds[0] > speeds[1] > speeds[2] > 0.0


def test_the_smoothed_path_is_continuous_in_position_and_heading() -> None:
    pieces = smoothed_pieces(Polyline([(0.0, 0.0), (4.0, 0.0), (4.0, 4.0), (8.0, 4.0)]), profile())
    for a, b in itertools.pairwise(pieces):
        end, start = a.pose_at(a.length_m), b.pose_at(0.0)
        assert math.hypot(end[0] - start[0], end[1] - start[1]) < 0.01
        assert abs(end[2] - start[2]) < 0.01
        assert b.s_start_m == pytest.approx(a.s_end_m)


def test_braking_allows_for_the_lag_and_meets_its_end_speed() -> None:
    assert braking_speed_mps(0.0, 0.3, 1.6, 0.4) == pytest.approx(0.3)
    assert braking_speed_mps(1.0, 0.0, 1.6, 0.4) < braking_speed_mps(1.0, 0.0, 1.6, 0.0)
    assert braking_speed_mps(1.0, 0.0, 1.6, 0.0) == pytest.approx(math.sqrt(2 * 1.6 * 1.0))


def test_lead_factor_slows_the_desired_point_between_the_free_and_the_largest_lead() -> None:
    assert lead_factor(0.1, 0.2, 0.6) == 1.0
    assert lead_factor(0.4, 0.2, 0.6) == pytest.approx(0.5)
    assert lead_factor(0.7, 0.2, 0.6) == 0.0


def test_the_desired_point_waits_for_a_rover_that_does_not_move() -> None:
    path = PlannedWaypointPath(CORNER, 1.0, 0.5, profile())
    still = Pose2D(0.0, 0.0, 0.0)
    state = None
    for k in range(1000):
        state = path.sample(k * 0.01, still)
    assert state is not None and not state.finished
    assert path.s_d_m <= path.max_lead_m + 1e-9
    assert state.v_d == pytest.approx(0.0, abs=1e-6)


def run_corner(reference: WaypointPath, lag_s: float = 0.05, arrives: bool = True
               ) -> dict[str, float | int | str | None]:
    scenario = Scenario(name="corner", reference=reference, controller=ControllerConfig(
        kind="discrete", A=5.0, k3=6.0).build(), limits=LIMITS,
        plant=PlantParams(motor_time_constant_s=lag_s, max_wheel_speed_radps=15.0, max_wheel_accel_radps2=25.0),
        initial_pose=Pose2D(0.0, 0.0, 0.0), dt_s=0.01, duration_s=40.0, goal_tolerance_m=0.05)
    result = run_scenario(scenario)
    assert (result.ended_by == "arrived") == arrives, result.ended_by
    return result.metrics


def test_the_planned_reference_keeps_to_a_corner_the_paper_one_swings_past() -> None:
    planned = run_corner(PlannedWaypointPath(CORNER, 1.0, 0.5, profile(lag_s=0.05)))
    # (The paper's reference leaves it beside the goal, 4 m after the corner: no arrival.)
    paper = run_corner(WaypointPath(CORNER, 1.0, 0.5, 0.5), arrives=False)
    assert isinstance(planned["path_cross_track_max_m"], float) and isinstance(paper["corner_overshoot_m"], float)
    assert planned["path_cross_track_max_m"] < 0.1
    assert paper["corner_overshoot_m"] > 3 * (planned["corner_overshoot_m"] or 0.0)
    assert planned["corner_sign_changes_max"] in (0, 1)
    # It still starts from rest, and its commands stay smooth.
    assert planned["v0_mps"] == 0.0
    assert isinstance(planned["peak_jerk_mps3"], float) and planned["peak_jerk_mps3"] < 40.0


def test_path_metrics_are_none_without_a_path_and_the_old_names_keep_their_meaning() -> None:
    metrics = run_corner(PlannedWaypointPath(CORNER, 1.0, 0.5, profile()))
    assert metrics["rms_cross_track_m"] == metrics["lateral_to_desired_rms_m"]
    steps = [s for s in run_scenario(Scenario(
        name="c", reference=PlannedWaypointPath(CORNER, 1.0, 0.5, profile()),
        controller=ControllerConfig(kind="discrete").build(), limits=LIMITS, plant=PlantParams(),
        initial_pose=Pose2D(0.0, 0.0, 0.0), dt_s=0.01, duration_s=2.0, goal_tolerance_m=0.05)).steps]
    for step in steps:
        step.path_cross_track_m = step.corner_outside_m = None
    stripped = tracking_metrics(steps)
    assert stripped["path_cross_track_max_m"] is None and stripped["corner_overshoot_m"] is None


@pytest.mark.parametrize("kind", ["pure_pursuit", "stanley"])
def test_the_baselines_follow_a_corner_and_stop_at_the_goal(kind: str) -> None:
    scenario = Scenario(name=kind, reference=PlannedWaypointPath(CORNER, 1.0, 0.5, profile()),
                        controller=ControllerConfig(kind=kind).build(), limits=LIMITS,
                        plant=PlantParams(motor_time_constant_s=0.05), initial_pose=Pose2D(0.0, 0.0, 0.0),
                        dt_s=0.01, duration_s=40.0, goal_tolerance_m=0.1)
    result = run_scenario(scenario)
    metrics = result.metrics
    assert isinstance(metrics["path_cross_track_max_m"], float) and metrics["path_cross_track_max_m"] < 0.5
    goal, rest = scenario.reference.goal, result.true_poses[-1]
    assert math.hypot(goal.x_m - rest.x_m, goal.y_m - rest.y_m) < 0.6
    assert abs(result.steps[-1].v_c_mps) < 0.05
