"""The planned waypoint path step by step, and the path a reference runs along, with answers
worked out by hand from the explicit step, the first-order smoothing and the lead bound."""

from __future__ import annotations

import math

import pytest

from service.tracking.geometry import Polyline
from service.tracking.paths import Line, PlannedWaypointPath, TimeWarp, Trajectory, WaypointPath, reference_path
from service.tracking.speed_profile import CornerPiece, ProfileLimits, corner_speed_mps, ramp_speed_limit_mps
from service.tracking.types import Pose2D

#: Speed 1, 0.5 m/s^2, a 0.1 s lag, 0.2 s smoothing; turn limits generous.
LIMITS = ProfileLimits(max_speed_mps=1.0, max_turn_rate_radps=5.0, max_wheel_rim_mps=1.2, track_width_m=0.4,
                       max_accel_mps2=0.5, max_ang_accel_radps2=2.0, actuator_lag_s=0.1)
STRAIGHT = [(0.0, 0.0), (10.0, 0.0)]
ELL = [(0.0, 0.0), (4.0, 0.0), (4.0, 4.0)]
GROW = 1.0 - math.exp(-0.5)  # one 0.1 s step of the 0.2 s smoothing


def test_construction_of_a_straight() -> None:
    path = PlannedWaypointPath(STRAIGHT, 1.0, 0.0, LIMITS)
    assert len(path.pieces) == 1 and path.smooth_length_m == 10.0
    assert path.caps_mps == [1.0]
    # The free lead is 0.2 m plus what a lag of 0.1 s trails at 1 m/s; the most 0.4 m more.
    assert path.free_lead_m == pytest.approx(0.3)
    assert path.max_lead_m == pytest.approx(0.7)
    given = PlannedWaypointPath(STRAIGHT, 1.0, 0.0, LIMITS, free_lead_m=0.5, max_lead_m=2.0)
    assert (given.free_lead_m, given.max_lead_m) == (0.5, 2.0)
    assert PlannedWaypointPath(STRAIGHT, 1.0, 0.0, LIMITS, free_lead_m=0.5).max_lead_m == pytest.approx(0.9)
    assert path.polyline.points == STRAIGHT
    assert path.planned_speed(5.0) == 1.0


def test_the_desired_point_moves_at_the_smoothed_speed_it_had() -> None:
    path = PlannedWaypointPath(STRAIGHT, 1.0, 0.0, LIMITS)
    rover = Pose2D(0.0, 0.0, 0.0)
    first = path.sample(0.0, rover)
    # No time has passed: the speed is still 0, the point at the start.
    assert (first.pose.x_m, first.pose.y_m, first.v_d, first.w_d, first.finished) == (0.0, 0.0, 0.0, 0.0, False)
    assert first.remaining_m == 10.0
    second = path.sample(0.1, rover)
    assert second.pose.x_m == 0.0  # it moved at the speed it had: 0
    assert second.v_d == pytest.approx(GROW)
    third = path.sample(0.2, rover)
    assert third.pose.x_m == pytest.approx(0.1 * GROW)
    assert third.v_d == pytest.approx(1.0 - math.exp(-1.0))
    assert third.remaining_m == pytest.approx(10.0 - 0.1 * GROW)
    # A time stamp that goes back moves nothing and smooths nothing.
    again = path.sample(0.15, rover)
    assert again.pose.x_m == pytest.approx(0.1 * GROW)
    assert again.v_d == pytest.approx(third.v_d)


def test_the_start_ramp_scales_the_target() -> None:
    path = PlannedWaypointPath(STRAIGHT, 1.0, 1.0, LIMITS)
    path.sample(0.0, Pose2D(0.0, 0.0, 0.0))
    # At t = 0.1 the target is 1 - exp(-0.1), smoothed by one step.
    assert path.sample(0.1, Pose2D(0.0, 0.0, 0.0)).v_d == pytest.approx((1.0 - math.exp(-0.1)) * GROW)


def test_the_lead_over_the_rover_is_bounded_and_slows_the_point() -> None:
    path = PlannedWaypointPath(STRAIGHT, 1.0, 0.0, LIMITS)
    rover = Pose2D(0.0, 0.0, 0.0)
    leads = []
    for k in range(100):
        desired = path.sample(0.1 * k, rover)
        leads.append(desired.pose.x_m)
    assert max(leads) == pytest.approx(0.7)
    assert leads[-1] == pytest.approx(0.7)
    # Held at the bound, where the lead factor is 0: the speed decays by exp(-0.5) a step.
    before = path.sample(10.0, rover).v_d
    assert path.sample(10.1, rover).v_d == pytest.approx(before * math.exp(-0.5))
    # The rover jumping ahead of the point drags it along: never behind the rover.
    desired = path.sample(10.1, Pose2D(3.0, 0.2, 0.0))
    assert desired.pose.x_m == pytest.approx(3.0)
    assert path.s_robot_m == pytest.approx(3.0)
    # The rover's closest point never goes back.
    path.sample(10.2, Pose2D(1.0, 0.0, 0.0))
    assert path.s_robot_m == pytest.approx(3.0)


def test_the_lead_bound_cuts_the_point_back() -> None:
    path = PlannedWaypointPath(STRAIGHT, 1.0, 0.0, LIMITS, free_lead_m=0.1, max_lead_m=0.2)
    rover = Pose2D(0.0, 0.0, 0.0)
    path.sample(0.0, rover)
    path.sample(0.1, rover)
    # A long step: the point would move 0.39 * 1.0 m; the bound holds it at 0.2 m.
    desired = path.sample(1.1, rover)
    assert desired.pose.x_m == pytest.approx(0.2)
    # At the bound the lead factor is 0: the speed decays toward 0 (by exp(-5) over the 1 s step).
    assert desired.v_d == pytest.approx(GROW * math.exp(-5.0))


def test_the_end_snaps_and_finishes() -> None:
    path = PlannedWaypointPath(STRAIGHT, 1.0, 0.0, LIMITS, free_lead_m=20.0, max_lead_m=30.0)
    path.sample(0.0, Pose2D(9.0, 0.0, 0.0))
    # The rover within a centimetre of the end: the point snaps to it.
    desired = path.sample(0.1, Pose2D(9.995, 0.0, 0.0))
    assert (desired.pose.x_m, desired.finished, desired.remaining_m) == (10.0, True, 0.0)
    path = PlannedWaypointPath(STRAIGHT, 1.0, 0.0, LIMITS, free_lead_m=20.0, max_lead_m=30.0)
    path.sample(0.0, Pose2D(9.0, 0.0, 0.0))
    desired = path.sample(0.1, Pose2D(9.985, 0.0, 0.0))
    assert desired.finished is False and desired.pose.x_m == pytest.approx(9.985)
    # Reset starts afresh.
    path.reset()
    assert path.sample(0.0, Pose2D(0.0, 0.0, 0.0)).pose.x_m == 0.0


def test_a_corner_turns_the_desired_point_with_w_equal_v_kappa() -> None:
    path = PlannedWaypointPath(ELL, 1.0, 0.0, LIMITS)
    assert [type(p).__name__ for p in path.pieces] == ["Piece", "CornerPiece", "Piece"]
    corner = path.pieces[1]
    assert isinstance(corner, CornerPiece)
    # A sharp corner at a low angular acceleration: its curve's ramps are short (the curvature turns
    # back before its peak would need longer ones), so the ramps, not the peak, set its speed.
    assert path.caps_mps[1] == ramp_speed_limit_mps(corner, LIMITS) < corner_speed_mps(corner.kappa_radpm, LIMITS)
    steepest = max(abs(b - a) for a, b in zip(corner.kappas, corner.kappas[1:], strict=False)) / corner.ds_m
    assert path.caps_mps[1] ** 2 * steepest == pytest.approx(LIMITS.max_ang_accel_radps2)
    assert path.caps_mps[0] == path.caps_mps[2] == 1.0
    # The posture on the corner's curve and its curvature there.
    middle = corner.s_start_m + 0.5 * corner.length_m
    pose, kappa = path.smooth_pose_at(middle)
    assert kappa == pytest.approx(corner.kappa_at(0.5 * corner.length_m))
    assert kappa > 0.0
    assert (pose.x_m, pose.y_m, pose.theta_rad) == pytest.approx(corner.pose_at(0.5 * corner.length_m))
    # On the straights: no curvature, the legs' postures.
    pose, kappa = path.smooth_pose_at(1.0)
    assert (pose.x_m, pose.y_m, pose.theta_rad, kappa) == (1.0, 0.0, 0.0, 0.0)
    pose, kappa = path.smooth_pose_at(path.smooth_length_m + 5.0)  # clamped to the end
    assert (pose.x_m, pose.y_m) == (pytest.approx(4.0), pytest.approx(4.0))
    assert pose.theta_rad == pytest.approx(math.pi / 2.0)
    pose, _ = path.smooth_pose_at(-1.0)
    assert (pose.x_m, pose.y_m) == (0.0, 0.0)
    # A rover on the desired point through the corner: w_d = v_d kappa, kappa 0.01 m ahead.
    path.reset()
    t, rover = 0.0, Pose2D(0.0, 0.0, 0.0)
    turning = []
    for _ in range(200):
        desired = path.sample(t, rover)
        rover = desired.pose
        if desired.w_d != 0.0:
            ahead = min(path.s_d_m + desired.v_d * 0.1, path.smooth_length_m)
            _, kappa_ahead = PlannedWaypointPath(ELL, 1.0, 0.0, LIMITS).smooth_pose_at(ahead)
            turning.append((desired.w_d, desired.v_d * kappa_ahead))
        t += 0.05
    assert turning
    assert all(w == pytest.approx(expected) for w, expected in turning)
    assert all(w > 0.0 for w, _ in turning)  # a right turn


def test_piece_of_walks_from_its_hint() -> None:
    path = PlannedWaypointPath(ELL, 1.0, 0.0, LIMITS)
    first, corner, last = path.pieces
    assert path._piece_of(0.0, 2) == 0
    assert path._piece_of(first.s_end_m, 0) == 1  # a piece's end is the next one's start
    assert path._piece_of(first.s_end_m - 1e-9, 2) == 0
    assert path._piece_of(corner.s_end_m, 0) == 2
    assert path._piece_of(last.s_end_m + 1.0, 0) == 2
    assert path._piece_of(-1.0, 5) == 0
    assert path._piece_of(corner.s_start_m + 0.01, -3) == 1


def test_the_rover_is_searched_from_its_piece_to_the_desired_points() -> None:
    path = PlannedWaypointPath(ELL, 1.0, 0.0, LIMITS, free_lead_m=20.0, max_lead_m=30.0)
    path.sample(0.0, Pose2D(0.0, 0.0, 0.0))
    # The rover beside the second leg while the point is still on the first: only the first
    # piece is searched, so its closest point is on the first leg, abreast of it (x = 3).
    path.sample(0.1, Pose2D(3.0, 3.0, 0.0))
    assert path.s_robot_m == pytest.approx(3.0)
    assert path._robot_piece == 0
    # Once the point is past it, the rover's closest point is found on the last leg.
    path.s_d_m = path.pieces[2].s_start_m + 1.0
    path._project_robot_smooth(Pose2D(4.2, 3.0, 0.0))
    assert path.s_robot_m == pytest.approx(path.pieces[2].s_start_m + (3.0 - path.pieces[2].y_m))
    assert path._robot_piece == 2


def test_remaining_from_keeps_the_limits_and_the_lead() -> None:
    path = PlannedWaypointPath(ELL, 0.8, 0.5, LIMITS, free_lead_m=0.4, max_lead_m=0.9)
    path.sample(0.0, Pose2D(0.0, 0.0, 0.0))
    path.sample(0.1, Pose2D(2.0, 0.0, 0.0))
    rest = path.remaining_from(Pose2D(2.0, 0.0, 0.0))
    assert isinstance(rest, PlannedWaypointPath)
    assert rest.points[0] == pytest.approx((2.0, 0.0)) and rest.points[-1] == (4.0, 4.0)
    assert (rest.v0_mps, rest.tau_s, rest.limits, rest.free_lead_m, rest.max_lead_m) == (0.8, 0.5, LIMITS, 0.4, 0.9)


def test_the_path_of_a_waypoint_reference_is_its_vertices() -> None:
    polyline = reference_path(WaypointPath(ELL, 0.5, 0.5, 0.5))
    assert isinstance(polyline, Polyline) and polyline.points == ELL
    planned = reference_path(PlannedWaypointPath(ELL, 0.5, 0.5, LIMITS))
    assert planned is not None and planned.points == ELL


def test_the_path_of_a_trajectory_is_its_curve_sampled_to_its_end() -> None:
    # 2 m north in 2 s at 1 m/s: samples every 1 mm, kept 5 cm apart, the end always.
    reference = Trajectory(Line(0.0, 1.0, 0.0, 1.0), TimeWarp(tau_s=0.0, tau2_s=0.0, duration_s=2.0))
    polyline = reference_path(reference)
    assert polyline is not None
    assert polyline.points[0] == (0.0, 1.0) and polyline.points[-1] == pytest.approx((2.0, 1.0))
    assert polyline.length_m == pytest.approx(2.0)
    gaps = polyline.lengths_m
    assert all(g >= 0.05 - 1e-12 for g in gaps[:-1])
    assert all(g < 0.052 for g in gaps)
    assert 38 <= len(gaps) <= 41
    # A coarser spacing keeps fewer.
    coarse = reference_path(reference, spacing_m=0.5)
    assert coarse is not None and len(coarse.lengths_m) == 4
    assert coarse.points[1] == pytest.approx((0.5, 1.0))
    # No spacing: every one of the 2001 samples, the second and the second-last included.
    every = reference_path(reference, spacing_m=0.0)
    assert every is not None and len(every.points) == 2001
    assert every.points[1] == pytest.approx((0.001, 1.0)) and every.points[-2] == pytest.approx((1.999, 1.0))


def test_an_endless_or_a_standing_trajectory_has_no_path() -> None:
    endless = Trajectory(Line(0.0, 0.0, 0.0, 1.0), TimeWarp(tau_s=0.0, tau2_s=0.0, duration_s=None))
    assert reference_path(endless) is None
    standing = Trajectory(Line(1.0, 1.0, 0.0, 0.0), TimeWarp(tau_s=0.0, tau2_s=0.0, duration_s=3.0))
    assert reference_path(standing) is None


def test_the_stop_ramp_is_off_the_braking_curve_replaces_it() -> None:
    assert PlannedWaypointPath(STRAIGHT, 1.0, 0.0, LIMITS).tau2_m == 0.0


def closest_s_by_brute_force(path: PlannedWaypointPath, x: float, y: float) -> float:
    """The arc length of the closest of 4001 points along the whole smoothed path."""
    n = 4000
    best_s, best_sq = 0.0, math.inf
    walker = PlannedWaypointPath(ELL, 1.0, 0.0, LIMITS)
    for i in range(n + 1):
        s = path.smooth_length_m * i / n
        pose, _ = walker.smooth_pose_at(s)
        d_sq = (pose.x_m - x) ** 2 + (pose.y_m - y) ** 2
        if d_sq < best_sq:
            best_s, best_sq = s, d_sq
    return best_s


@pytest.mark.parametrize("rover", [(3.5, 0.3), (3.9, 0.5), (4.3, -0.2), (2.0, -0.5), (4.5, 2.0), (3.95, 0.05)])
def test_the_rovers_closest_point_is_the_nearest_of_all_pieces(rover: tuple[float, float]) -> None:
    path = PlannedWaypointPath(ELL, 1.0, 0.0, LIMITS)
    path.s_d_m = path.smooth_length_m  # the whole path in the search
    path._project_robot_smooth(Pose2D(rover[0], rover[1], 0.0))
    assert path.s_robot_m == pytest.approx(closest_s_by_brute_force(path, *rover), abs=3e-3)


def test_the_end_snaps_when_the_desired_point_is_within_a_centimetre() -> None:
    path = PlannedWaypointPath(STRAIGHT, 1.0, 0.0, LIMITS, free_lead_m=20.0, max_lead_m=30.0)
    path.sample(0.0, Pose2D(9.0, 0.0, 0.0))
    path.s_d_m = 9.995
    desired = path.sample(0.0, Pose2D(9.0, 0.0, 0.0))  # no time: the point stays, then snaps
    assert (desired.pose.x_m, desired.finished) == (10.0, True)


def test_the_target_speed_is_taken_ahead_by_the_smoothing_time() -> None:
    # At s = 8.8 and 1 m/s, 0.1 s on: the point is at 8.9, the target taken 0.2 s ahead at 9.1,
    # where the braking curve allows -0.05 + sqrt(0.0025 + 0.9) (0.9 m to the end).
    path = PlannedWaypointPath(STRAIGHT, 1.0, 0.0, LIMITS, free_lead_m=20.0, max_lead_m=30.0)
    path.sample(0.0, Pose2D(8.8, 0.0, 0.0))
    path.s_d_m, path._v_r = 8.8, 1.0
    desired = path.sample(0.1, Pose2D(8.8, 0.0, 0.0))
    target = -0.05 + math.sqrt(0.0025 + 0.9)
    assert desired.pose.x_m == pytest.approx(8.9)
    assert desired.v_d == pytest.approx(1.0 + (target - 1.0) * GROW)
