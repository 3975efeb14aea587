"""Regulated Pure Pursuit and Stanley against closed forms worked out by hand.

Frame: NED, x north, y east; in the robot's frame x is forward and y to the right.
"""

from __future__ import annotations

import math

import pytest

from service.tracking.baselines import (
    PathFollower,
    RegulatedPurePursuit,
    RppParams,
    Stanley,
    StanleyParams,
    approach_velocity_constraint_mps,
    curvature_constraint_mps,
    lookahead_distance_m,
    lookahead_point,
    pure_pursuit_curvature,
    stanley_steering,
    to_robot_frame,
)
from service.tracking.control import LocalError
from service.tracking.geometry import Polyline
from service.tracking.types import Pose2D, Twist2D

NORTH_10 = Polyline([(0.0, 0.0), (10.0, 0.0)])
NORTH_1 = Polyline([(0.0, 0.0), (1.0, 0.0)])
ELL = Polyline([(0.0, 0.0), (2.0, 0.0), (2.0, 2.0)])


def test_lookahead_scales_with_speed_within_its_clamp() -> None:
    assert lookahead_distance_m(0.4, 1.5, 0.3, 0.9) == pytest.approx(0.6)
    assert lookahead_distance_m(-0.4, 1.5, 0.3, 0.9) == pytest.approx(0.6)  # reversing: |v|
    assert lookahead_distance_m(0.1, 1.5, 0.3, 0.9) == 0.3
    assert lookahead_distance_m(1.0, 1.5, 0.3, 0.9) == 0.9
    assert lookahead_distance_m(0.4, 2.0, 0.3, 0.9) == pytest.approx(0.8)


def test_pure_pursuit_curvature_is_two_y_over_l_squared() -> None:
    assert pure_pursuit_curvature(1.0, 0.5) == pytest.approx(2.0 * 0.5 / 1.25)
    assert pure_pursuit_curvature(1.0, -0.5) == pytest.approx(-0.8)
    assert pure_pursuit_curvature(0.5, 0.5) == pytest.approx(2.0)  # 2 y / L^2 = 1 / 0.5
    assert pure_pursuit_curvature(0.0, 0.0) == 0.0
    # A lookahead point within ~3e-5 m of the robot: no curvature (not 2 y / L^2 = 1e5).
    assert pure_pursuit_curvature(1e-5, 1e-5) == 0.0
    # Exactly on the threshold (x^2 + y^2 is 1e-9 in doubles): still none.
    x, y = 1.8598112564979348e-05, 2.5575578371179747e-05
    assert x * x + y * y == 1e-9
    assert pure_pursuit_curvature(x, y) == 0.0
    assert pure_pursuit_curvature(x, 1.0001 * y) == pytest.approx(2.0 * 1.0001 * y / (x * x + (1.0001 * y) ** 2))


def test_curvature_constraint_scales_below_the_minimum_radius() -> None:
    assert curvature_constraint_mps(0.5, 2.0, 0.9) == pytest.approx(0.5 * 0.5 / 0.9)
    assert curvature_constraint_mps(0.5, -2.0, 0.9) == pytest.approx(0.5 * 0.5 / 0.9)
    assert curvature_constraint_mps(0.5, 1.0, 0.9) == 0.5
    assert curvature_constraint_mps(0.5, 0.0, 0.9) == 0.5
    assert curvature_constraint_mps(0.8, 4.0, 1.0) == pytest.approx(0.2)
    # On the minimum radius itself the speed is not scaled: exactly v (0.1 * 0.7 / 0.7 would
    # round to 0.09999999999999999).
    assert abs(1.0 / (1.0 / 0.7)) == 0.7
    assert curvature_constraint_mps(0.1, 1.0 / 0.7, 0.7) == 0.1


def test_approach_velocity_scales_with_the_distance_left_down_to_its_minimum() -> None:
    assert approach_velocity_constraint_mps(0.5, 0.3, 0.6, 0.05) == pytest.approx(0.25)
    assert approach_velocity_constraint_mps(0.5, 0.03, 0.6, 0.05) == 0.05
    assert approach_velocity_constraint_mps(0.5, 1.0, 0.6, 0.05) == 0.5
    # At the approach distance itself: not scaled, exactly v (not 0.1 * 0.7 / 0.7).
    assert approach_velocity_constraint_mps(0.1, 0.7, 0.7, 0.05) == 0.1
    # Never above the speed it is given, even when that is below the minimum.
    assert approach_velocity_constraint_mps(0.02, 0.3, 0.6, 0.05) == 0.02


def test_lookahead_point_is_the_first_path_point_that_far_or_the_goal() -> None:
    px, py = lookahead_point(NORTH_10, 0.0, 0.0, 0.0, 0.99)
    assert (px, py) == (pytest.approx(1.0, abs=1e-9), 0.0)
    # 0.2 m beside the path: the first point 0.6 m away is at s >= sqrt(0.32) = 0.566, on a 2 cm grid 0.58.
    px, py = lookahead_point(NORTH_10, 0.0, 0.0, 0.2, 0.6)
    assert (px, py) == (pytest.approx(0.58, abs=1e-9), 0.0)
    # A point exactly the lookahead away is the one.
    assert lookahead_point(NORTH_10, 1.0, 0.0, 0.0, 1.0) == (1.0, 0.0)
    # Searched from the robot's closest point on, not from the start.
    px, _ = lookahead_point(NORTH_10, 5.0, 5.0, 0.0, 0.99)
    assert px == pytest.approx(6.0, abs=1e-9)
    # Around a corner: from (2, 0), 1 m along the second leg.
    assert lookahead_point(ELL, 2.0, 2.0, 0.0, 0.99) == (pytest.approx(2.0), pytest.approx(1.0, abs=1e-9))
    # From (2, 0.5) on the second leg: 0.985 m on is y >= 1.485, on the grid 1.50.
    assert lookahead_point(ELL, 2.0, 2.0, 0.5, 0.985) == (pytest.approx(2.0), pytest.approx(1.5, abs=1e-9))
    # None that far: the goal.
    assert lookahead_point(ELL, 0.0, 0.0, 0.0, 10.0) == (2.0, 2.0)
    assert lookahead_point(ELL, 4.0, 2.0, 2.0, 0.5) == (2.0, 2.0)


def test_to_robot_frame_is_forward_and_right() -> None:
    pose = Pose2D(1.0, 2.0, math.pi / 6.0)
    c, s = math.cos(pose.theta_rad), math.sin(pose.theta_rad)
    # 2 m ahead and 1 m to the right (right of heading theta is theta + 90 degrees in NED).
    point = (1.0 + 2.0 * c - 1.0 * s, 2.0 + 2.0 * s + 1.0 * c)
    assert to_robot_frame(pose, *point) == (pytest.approx(2.0), pytest.approx(1.0))
    assert to_robot_frame(Pose2D(1.0, 1.0, math.pi / 2.0), 2.0, 1.0) == (pytest.approx(0.0, abs=1e-12),
                                                                      pytest.approx(-1.0))


def test_a_path_follower_takes_the_cruise_speed_only_without_its_own() -> None:
    follower = PathFollower(None)
    assert follower.speed_mps == PathFollower.DEFAULT_SPEED_MPS == 0.5
    follower.bind(NORTH_10)
    assert follower.speed_mps == 0.5
    follower.bind(NORTH_10, cruise_mps=0.8)
    assert follower.speed_mps == 0.8
    own = PathFollower(0.3)
    own.bind(NORTH_10, cruise_mps=0.8)
    assert own.speed_mps == 0.3
    assert own.path is not None and own.path.path is NORTH_10
    own.path.project(3.0, 0.0)
    assert own.path.s_m == 3.0
    own.reset()
    assert own.path.s_m is None
    PathFollower(None).reset()  # nothing bound: nothing to reset
    with pytest.raises(TypeError, match="follows a path"):
        own.step(LocalError(0.0, 0.0, 0.0), 0.0, 0.0, 0.1)
    with pytest.raises(NotImplementedError):
        own.follow(Pose2D(0.0, 0.0, 0.0), Twist2D(0.0, 0.0), 0.1)


def rpp(params: RppParams | None = None, cruise_mps: float = 0.6, path: Polyline = NORTH_10) -> RegulatedPurePursuit:
    follower = RegulatedPurePursuit(params or RppParams())
    follower.bind(path, cruise_mps=cruise_mps)
    return follower


def test_rpp_defaults_are_nav2s() -> None:
    p = RppParams()
    assert (p.desired_linear_vel_mps, p.lookahead_time_s, p.min_lookahead_m, p.max_lookahead_m) == (None, 1.5, 0.3, 0.9)
    assert (p.regulated_min_radius_m, p.regulated_min_speed_mps, p.approach_distance_m, p.min_approach_mps) == (
        0.9, 0.25, 0.6, 0.05)
    assert (p.rotate_to_heading_min_angle_rad, p.rotate_to_heading_radps, p.goal_tolerance_m) == (0.785, 1.8, 0.05)
    assert RegulatedPurePursuit(RppParams(desired_linear_vel_mps=0.7)).speed_mps == 0.7


def test_rpp_on_a_gentle_arc_at_cruise_speed() -> None:
    # 0.2 m right of a straight path, at 0.4 m/s: lookahead 0.6 m, the point (0.58, 0) on the path,
    # (0.58, -0.2) in the robot's frame: kappa = -0.4 / 0.3764, radius 0.94 m > 0.9: no regulation.
    out = rpp().follow(Pose2D(0.0, 0.2, 0.0), Twist2D(0.4, 0.0), 0.1)
    kappa = 2.0 * -0.2 / (0.58 ** 2 + 0.2 ** 2)
    assert out.v_c == 0.6
    assert out.w_c == pytest.approx(0.6 * kappa, rel=1e-9)


def test_rpp_regulates_the_speed_by_curvature() -> None:
    # 0.15 m off at rest: lookahead 0.3 m, the point at s = 0.26 (>= sqrt(0.0675)), (0.26, -0.15)
    # in the robot's frame: radius 0.0901 / 0.3 = 0.3003 m < 0.9. The speed scales by r / 0.9,
    # so the turn rate is v0 / 0.9 whatever the radius.
    radius = (0.26 ** 2 + 0.15 ** 2) / 0.3
    out = rpp(RppParams(regulated_min_speed_mps=0.1)).follow(Pose2D(0.0, 0.15, 0.0), Twist2D(0.0, 0.0), 0.1)
    assert out.v_c == pytest.approx(0.6 * radius / 0.9, rel=1e-9)
    assert out.w_c == pytest.approx(-0.6 / 0.9, rel=1e-9)
    # Not below the regulated minimum speed (Nav2's default 0.25).
    out = rpp().follow(Pose2D(0.0, 0.15, 0.0), Twist2D(0.0, 0.0), 0.1)
    assert out.v_c == 0.25
    assert out.w_c == pytest.approx(-0.25 / radius, rel=1e-9)
    # And the minimum never raises a slower cruise speed.
    out = rpp(cruise_mps=0.2).follow(Pose2D(0.0, 0.15, 0.0), Twist2D(0.0, 0.0), 0.1)
    assert out.v_c == pytest.approx(0.2)


def test_rpp_rotates_to_heading_when_the_point_is_more_than_45_degrees_off() -> None:
    # 0.5 m right of the path at rest: the lookahead point (0, 0) is straight to the left.
    out = rpp().follow(Pose2D(0.0, 0.5, 0.0), Twist2D(0.0, 0.0), 0.1)
    assert (out.v_c, out.w_c) == (0.0, -1.8)
    out = rpp().follow(Pose2D(0.0, -0.5, 0.0), Twist2D(0.0, 0.0), 0.1)
    assert (out.v_c, out.w_c) == (0.0, 1.8)
    # Facing away from the path (south): the point is behind.
    out = rpp().follow(Pose2D(1.0, 0.0, math.pi), Twist2D(0.0, 0.0), 0.1)
    assert out.v_c == 0.0 and abs(out.w_c) == 1.8
    # 40 degrees off is followed, not rotated to.
    out = rpp(RppParams(rotate_to_heading_min_angle_rad=math.radians(31.0))).follow(
        Pose2D(0.0, 0.15, 0.0), Twist2D(0.0, 0.0), 0.1)
    assert out.v_c > 0.0  # atan2(0.15, 0.26) = 30 degrees
    out = rpp(RppParams(rotate_to_heading_min_angle_rad=math.radians(29.0))).follow(
        Pose2D(0.0, 0.15, 0.0), Twist2D(0.0, 0.0), 0.1)
    assert (out.v_c, out.w_c) == (0.0, -1.8)


def test_rpp_slows_on_the_approach_and_stops_at_the_goal() -> None:
    # 0.3 m before the end of a 1 m path, on it: the lookahead point is the goal, straight ahead;
    # the speed scales by 0.3 / 0.6.
    out = rpp(path=NORTH_1).follow(Pose2D(0.7, 0.0, 0.0), Twist2D(0.4, 0.0), 0.1)
    assert (out.v_c, out.w_c) == (pytest.approx(0.3), 0.0)
    # Beside it, the distance left along the path (0.3) is less than to the goal (0.316): the goal
    # at (0.3, -0.1) in the robot's frame, kappa = -2, radius 0.5 (regulated), then the approach.
    out = rpp(path=NORTH_1).follow(Pose2D(0.7, 0.1, 0.0), Twist2D(0.4, 0.0), 0.1)
    v = 0.6 * 0.5 / 0.9 * 0.3 / 0.6
    assert (out.v_c, out.w_c) == (pytest.approx(v), pytest.approx(-2.0 * v))
    # 6 cm short: slow but going; 4 cm short: within the goal tolerance, stopped.
    out = rpp(path=NORTH_1).follow(Pose2D(0.94, 0.0, 0.0), Twist2D(0.1, 0.0), 0.1)
    assert out.v_c == pytest.approx(0.06)
    out = rpp(path=NORTH_1).follow(Pose2D(0.96, 0.0, 0.0), Twist2D(0.1, 0.0), 0.1)
    assert (out.v_c, out.w_c) == (0.0, 0.0)
    # Past the end: stopped.
    out = rpp(path=NORTH_1).follow(Pose2D(1.2, 0.0, 0.0), Twist2D(0.1, 0.0), 0.1)
    assert (out.v_c, out.w_c) == (0.0, 0.0)
    # Near the goal in a straight line but far from it along the path: not the goal.
    loop = Polyline([(0.0, 0.0), (2.0, 0.0), (2.0, 2.0), (0.0, 2.0), (0.0, 0.04)])
    out = rpp(path=loop).follow(Pose2D(0.0, 0.0, 0.0), Twist2D(0.4, 0.0), 0.1)
    assert out.v_c > 0.0


def test_rpp_needs_its_path() -> None:
    with pytest.raises(AssertionError, match="bind"):
        RegulatedPurePursuit(RppParams()).follow(Pose2D(0.0, 0.0, 0.0), Twist2D(0.0, 0.0), 0.1)


def test_stanley_steering_is_heading_plus_atan_of_the_cross_track_term() -> None:
    assert stanley_steering(0.1, 0.2, 1.0, 0.5, 1.0) == pytest.approx(0.1 + math.atan(0.1))
    assert stanley_steering(-0.1, -0.4, 2.0, 0.5, 1.0) == pytest.approx(-0.1 - math.atan(0.1))
    # At rest the cross-track term is a right angle; reversing counts as rest.
    assert stanley_steering(0.0, 1.0, 0.0, 0.5, 2.0) == pytest.approx(math.pi / 2.0)
    assert stanley_steering(0.0, 1.0, -1.0, 0.5, 2.0) == pytest.approx(math.pi / 2.0)
    # Clipped to the largest steering angle either way.
    assert stanley_steering(1.5, 0.0, 1.0, 0.5, 1.0) == 1.0
    assert stanley_steering(-1.5, 0.0, 1.0, 0.5, 1.0) == -1.0


def stanley(params: StanleyParams | None = None, path: Polyline = NORTH_10) -> Stanley:
    follower = Stanley(params or StanleyParams())
    follower.bind(path, cruise_mps=0.6)
    return follower


def test_stanley_defaults_are_pythonroboticss() -> None:
    p = StanleyParams()
    assert (p.target_speed_mps, p.k, p.Kp, p.wheelbase_m) == (None, 0.5, 1.0, 0.5)
    assert p.max_steer_rad == pytest.approx(math.radians(60.0))
    assert (p.approach_distance_m, p.min_approach_mps, p.goal_tolerance_m) == (0.6, 0.05, 0.05)
    assert Stanley(StanleyParams(target_speed_mps=0.9)).speed_mps == 0.9


def test_stanley_turns_by_the_heading_and_the_front_points_cross_track_error() -> None:
    # 0.2 m right of a north path heading 0.1 rad right: the front point, 0.5 m ahead, is
    # 0.2 + 0.5 sin(0.1) to the right; the path is to its left (a negative e_fa).
    pose = Pose2D(0.0, 0.2, 0.1)
    e_front = 0.2 + 0.5 * math.sin(0.1)
    out = stanley(StanleyParams(Kp=0.5)).follow(pose, Twist2D(0.4, 0.0), 0.1)
    v = 0.4 + 0.5 * (0.6 - 0.4)
    delta = -0.1 + math.atan2(0.5 * -e_front, v)
    assert out.v_c == pytest.approx(v)
    assert out.w_c == pytest.approx(v * math.tan(delta) / 0.5, rel=1e-9)
    # With the default Kp = 1 the speed is the target in one step; a longer wheelbase turns slower.
    out = stanley(StanleyParams(wheelbase_m=1.0)).follow(Pose2D(0.0, -0.3, 0.0), Twist2D(0.4, 0.0), 0.1)
    assert out.v_c == pytest.approx(0.6)
    assert out.w_c == pytest.approx(0.6 * math.tan(math.atan2(0.5 * 0.3, 0.6)) / 1.0, rel=1e-9)


def test_stanley_steering_is_clipped_at_sixty_degrees() -> None:
    out = stanley().follow(Pose2D(0.0, 0.0, 1.5), Twist2D(0.6, 0.0), 0.1)
    # The front point is far right of the path and the heading 86 degrees off: clipped at -60.
    assert out.w_c == pytest.approx(0.6 * math.tan(-math.radians(60.0)) / 0.5, rel=1e-9)


def test_stanley_slows_on_the_approach_and_stops_at_or_past_the_goal() -> None:
    # 0.1 m before the end: the front point is 0.4 m past it (its distance 0.4, the path's
    # end point is to its... dead ahead, taken as the right). The distance left is the front's
    # (0 + 0.5), the goal 0.1 m: target 0.6 * 0.1 / 0.6.
    out = stanley().follow(Pose2D(9.9, 0.0, 0.0), Twist2D(0.4, 0.0), 0.1)
    assert out.v_c == pytest.approx(0.1)
    assert out.w_c == pytest.approx(0.1 * math.tan(-math.radians(60.0)) / 0.5, rel=1e-9)
    # 3 cm short: within the goal tolerance and its front within two wheelbases: stopped.
    assert stanley().follow(Pose2D(9.97, 0.0, 0.0), Twist2D(0.1, 0.0), 0.1) == stanley().follow(
        Pose2D(10.1, 0.3, 0.0), Twist2D(0.1, 0.0), 0.1)
    out = stanley().follow(Pose2D(9.97, 0.0, 0.0), Twist2D(0.1, 0.0), 0.1)
    assert (out.v_c, out.w_c) == (0.0, 0.0)
    # Exactly abreast of the goal, off to the side: past it, stopped.
    out = stanley().follow(Pose2D(10.0, 0.5, 0.0), Twist2D(0.1, 0.0), 0.1)
    assert (out.v_c, out.w_c) == (0.0, 0.0)
    # Short of it and 0.3 m beside it: going, at the approach speed for the goal 0.3 m away.
    out = stanley().follow(Pose2D(9.99, 0.3, 0.0), Twist2D(0.4, 0.0), 0.1)
    assert out.v_c == pytest.approx(math.hypot(0.01, 0.3))
    # Far from the end the cruise speed.
    out = stanley().follow(Pose2D(2.0, 0.0, 0.0), Twist2D(0.4, 0.0), 0.1)
    assert (out.v_c, out.w_c) == (pytest.approx(0.6), pytest.approx(0.0))


def test_stanley_past_the_goal_counts_only_on_the_last_leg() -> None:
    # A U: north 2, east 1, south 2; the start (0, 0) is "past" the goal (0, 1) along the last
    # leg's direction (south), but the front point is on the first leg: the rover goes.
    u = Polyline([(0.0, 0.0), (2.0, 0.0), (2.0, 1.0), (0.0, 1.0)])
    out = stanley(path=u).follow(Pose2D(-0.2, 0.0, 0.0), Twist2D(0.4, 0.0), 0.1)
    assert out.v_c == pytest.approx(0.6)


def test_stanley_needs_its_path() -> None:
    with pytest.raises(AssertionError, match="bind"):
        Stanley(StanleyParams()).follow(Pose2D(0.0, 0.0, 0.0), Twist2D(0.0, 0.0), 0.1)


def test_rpp_goal_checks_at_their_edges() -> None:
    east = Polyline([(0.0, 0.0), (0.0, 1.0)])
    # 4 cm short of a goal at (0, 1): the distance to the goal is 0.04 (y counts), stopped.
    out = rpp(path=east).follow(Pose2D(0.0, 0.96, math.pi / 2.0), Twist2D(0.1, 0.0), 0.1)
    assert (out.v_c, out.w_c) == (0.0, 0.0)
    # Exactly the goal tolerance away is not within it (0.25 m, exact in binary).
    out = rpp(RppParams(goal_tolerance_m=0.25), path=NORTH_1).follow(Pose2D(0.75, 0.0, 0.0), Twist2D(0.1, 0.0), 0.1)
    assert out.v_c == pytest.approx(0.6 * 0.25 / 0.6)
    # Within the tolerance but exactly max_lookahead of path left: not yet the goal.
    params = RppParams(goal_tolerance_m=0.5, max_lookahead_m=0.25)
    out = rpp(params, path=NORTH_1).follow(Pose2D(0.75, 0.0, 0.0), Twist2D(0.1, 0.0), 0.1)
    assert out.v_c == pytest.approx(0.25)
    # Exactly 1 mm of path left (no goal tolerance): the end, stopped.
    tiny = Polyline([(0.0, 0.0), (0.002, 0.0)])
    out = rpp(RppParams(goal_tolerance_m=0.0), path=tiny).follow(Pose2D(0.001, 0.0, 0.0), Twist2D(0.1, 0.0), 0.1)
    assert (out.v_c, out.w_c) == (0.0, 0.0)


def test_rpp_rotates_only_beyond_the_angle_not_at_it() -> None:
    # 0.1 m right of the path with a lookahead of hypot(0.1, 0.1): the point (0.1, 0) is at
    # exactly 45 degrees to the left: followed (curvature 2 * -0.1 / 0.02 = -10), not rotated to.
    lookahead = math.hypot(0.1, 0.1)
    params = RppParams(min_lookahead_m=lookahead, max_lookahead_m=lookahead,
                       rotate_to_heading_min_angle_rad=math.pi / 4, regulated_min_speed_mps=0.0)
    out = rpp(params).follow(Pose2D(0.0, 0.1, 0.0), Twist2D(0.0, 0.0), 0.1)
    assert out.v_c == pytest.approx(0.6 * 0.1 / 0.9)
    assert out.w_c == pytest.approx(-0.6 / 0.9)


EAST_10 = Polyline([(0.0, 0.0), (0.0, 10.0)])


def test_stanley_front_point_on_an_eastward_path() -> None:
    # 0.2 m north of an eastward path, heading 0.3 rad north of east: the front point is at
    # x = 0.2 + 0.5 cos(theta), to the left of the path (negative), so e_fa = +x; theta_e = 0.3.
    theta = math.pi / 2.0 - 0.3
    front_x = 0.2 + 0.5 * math.cos(theta)
    out = stanley(path=EAST_10).follow(Pose2D(0.2, 1.0, theta), Twist2D(0.4, 0.0), 0.1)
    delta = 0.3 + math.atan2(0.5 * front_x, 0.6)
    assert out.v_c == pytest.approx(0.6)
    assert out.w_c == pytest.approx(0.6 * math.tan(delta) / 0.5, rel=1e-9)


def test_stanley_goal_and_past_the_end_on_an_eastward_path() -> None:
    # 3 cm short of (0, 10): stopped (the distance to the goal counts y).
    out = stanley(path=EAST_10).follow(Pose2D(0.0, 9.97, math.pi / 2.0), Twist2D(0.1, 0.0), 0.1)
    assert (out.v_c, out.w_c) == (0.0, 0.0)
    # 0.1 m past the end, 0.3 m off to the side: past it along the last leg, stopped.
    out = stanley(path=EAST_10).follow(Pose2D(0.3, 10.1, math.pi / 2.0), Twist2D(0.1, 0.0), 0.1)
    assert (out.v_c, out.w_c) == (0.0, 0.0)
    # 1 m short and 0.3 m off to the side: not past it, going at the cruise speed (the goal
    # 1.04 m away, 0.5 + 0.5 m left from the front point: beyond the approach distance).
    out = stanley(path=EAST_10).follow(Pose2D(0.3, 9.0, math.pi / 2.0), Twist2D(0.4, 0.0), 0.1)
    assert out.v_c == pytest.approx(0.6)


def test_stanley_goal_check_edges() -> None:
    # Exactly the tolerance from the goal (0.25 m, exact in binary): not within it; going at the
    # approach speed for 0.25 m (the front point's 0.5 m left is more).
    out = stanley(StanleyParams(goal_tolerance_m=0.25), path=NORTH_1).follow(
        Pose2D(0.75, 0.0, 0.0), Twist2D(0.4, 0.0), 0.1)
    assert out.v_c == pytest.approx(0.25)
    # Within a loose tolerance but exactly two wheelbases left from the front point (0.5 + 0.5):
    # not the goal yet.
    out = stanley(StanleyParams(goal_tolerance_m=2.0), path=NORTH_1).follow(
        Pose2D(0.0, 0.0, 0.0), Twist2D(0.4, 0.0), 0.1)
    assert out.v_c == pytest.approx(0.6)
