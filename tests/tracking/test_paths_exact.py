"""References at general parameters against their closed forms (line heading, circle
radius and rate, figure-eight period, the time warp's ramps), and the waypoint path's
edge cases: the end snap, short legs, two-point paths, the robot-triggered snap."""

from __future__ import annotations

import math

import pytest

from service.tracking.paths import (
    Circle,
    Line,
    NumericCurve,
    TimeWarp,
    Trajectory,
    WaypointPath,
    compile_expression,
    figure_eight,
)
from service.tracking.types import NonFiniteInputError, Pose2D

ORIGIN = Pose2D(0.0, 0.0, 0.0)
NO_RAMPS = TimeWarp(tau_s=0.0, tau2_s=0.0, duration_s=None)


def pose_tuple(pose: Pose2D) -> tuple[float, float, float]:
    return (pose.x_m, pose.y_m, pose.theta_rad)


# --- trajectories ---------------------------------------------------------------------------


@pytest.mark.parametrize("heading", [2.5, -1.2, 0.7])
def test_line_at_a_general_heading_and_speed(heading: float) -> None:
    ref = Trajectory(Line(1.0, -2.0, heading, 1.7), NO_RAMPS)
    for t in (0.0, 0.4, 3.0):
        state = ref.sample(t, ORIGIN)
        assert pose_tuple(state.pose) == pytest.approx(
            (1.0 + 1.7 * t * math.cos(heading), -2.0 + 1.7 * t * math.sin(heading), heading), abs=1e-12)
        assert state.v_d == pytest.approx(1.7)
        assert state.w_d == pytest.approx(0.0, abs=1e-12)
        assert not state.finished


@pytest.mark.parametrize("rate", [0.4, -0.4])
def test_circle_radius_rate_and_heading(rate: float) -> None:
    circle = Circle(1.0, -2.0, 2.5, 0.3, rate)
    ref = Trajectory(circle, NO_RAMPS)
    for t in (0.0, 1.0, 7.5):
        phase = 0.3 + rate * t
        state = ref.sample(t, ORIGIN)
        assert (state.pose.x_m, state.pose.y_m) == pytest.approx(
            (1.0 + 2.5 * math.cos(phase), -2.0 + 2.5 * math.sin(phase)), abs=1e-12)
        assert math.dist((state.pose.x_m, state.pose.y_m), (1.0, -2.0)) == pytest.approx(2.5)
        assert state.v_d == pytest.approx(2.5 * abs(rate))  # r |k| = 1 m/s
        assert state.w_d == pytest.approx(rate)  # the turn rate is the circle's rate, either way round
        # Tangent: 90 degrees ahead of the radius in the sense of travel.
        tangent = phase + math.copysign(math.pi / 2, rate)
        assert math.cos(state.pose.theta_rad - tangent) == pytest.approx(1.0)
    dx, dy, ddx, ddy = circle.derivatives(2.0)
    phase = 0.3 + rate * 2.0
    assert (dx, dy, ddx, ddy) == pytest.approx((-1.0 * math.sin(phase) * math.copysign(1, rate),
                                                1.0 * math.cos(phase) * math.copysign(1, rate),
                                                -0.4 * math.cos(phase), -0.4 * math.sin(phase)))


def test_figure_eight_period_size_and_speed() -> None:
    curve = figure_eight(1.0, -2.0, 3.0, 20.0)
    omega = 2.0 * math.pi / 20.0
    for u in (0.0, 1.3, 7.0):
        assert curve.position(u + 20.0) == pytest.approx(curve.position(u), abs=1e-9)  # one loop per period
        # Half a period on: mirrored across x = cx (the other lobe), the same y.
        (x, y), (x_half, y_half) = curve.position(u), curve.position(u + 10.0)
        assert (x_half - 1.0, y_half) == pytest.approx((-(x - 1.0), y), abs=1e-9)
    assert curve.position(5.0) == pytest.approx((4.0, -2.0), abs=1e-12)  # a quarter: the right extreme
    assert curve.position(15.0) == pytest.approx((-2.0, -2.0), abs=1e-12)
    assert curve.position(2.5) == pytest.approx((1.0 + 3.0 * math.sqrt(0.5), -2.0 + 1.5), abs=1e-12)
    # x = cx + a sin(wu), y = cy + a sin(wu) cos(wu): at u = 0, x' = y' = a w, x'' = y'' = 0.
    assert curve.derivatives(0.0) == pytest.approx((3.0 * omega, 3.0 * omega, 0.0, 0.0), abs=1e-6)
    # At a quarter period: x' = 0, y' = -a w, x'' = -a w^2, y'' = 0.
    assert curve.derivatives(5.0) == pytest.approx((0.0, -3.0 * omega, -3.0 * omega**2, 0.0), abs=1e-5)
    state = Trajectory(curve, NO_RAMPS).sample(0.0, ORIGIN)
    assert state.v_d == pytest.approx(3.0 * omega * math.sqrt(2.0), rel=1e-6)
    assert state.pose.theta_rad == pytest.approx(math.pi / 4)


def test_numeric_curve_derivatives_match_the_analytic_ones() -> None:
    numeric = NumericCurve(lambda u: 2.0 * math.cos(0.7 * u) + u, lambda u: math.sin(1.3 * u) * 3.0)
    u = 0.9
    expected = (-1.4 * math.sin(0.7 * u) + 1.0, 3.9 * math.cos(1.3 * u),
                -0.98 * math.cos(0.7 * u), -5.07 * math.sin(1.3 * u))
    assert numeric.derivatives(u) == pytest.approx(expected, abs=1e-5)
    assert numeric.position(u) == (2.0 * math.cos(0.63) + 0.9, math.sin(1.17) * 3.0)


def test_time_warp_without_a_start_ramp_but_with_a_stop_ramp() -> None:
    T, tau2 = 6.0, 0.8
    warp = TimeWarp(tau_s=0.0, tau2_s=tau2, duration_s=T)
    for t in (0.0, 1.0, 5.0, 5.9, 6.0):
        assert warp.u(t) == pytest.approx(t - tau2 * (math.exp(-(T - t) / tau2) - math.exp(-T / tau2)), abs=1e-12)
        u_dot, u_ddot = warp.rates(t)
        assert u_dot == pytest.approx(1.0 - math.exp(-(T - t) / tau2), abs=1e-12)
        assert u_ddot == pytest.approx(-math.exp(-(T - t) / tau2) / tau2, abs=1e-12)
    ref = Trajectory(Line(0.0, 0.0, 0.5, 2.0), warp)
    # Full speed at once (no start ramp), down to rest at T.
    assert ref.sample(0.0, ORIGIN).v_d == pytest.approx(2.0 * (1.0 - math.exp(-T / tau2)))
    assert ref.sample(6.0, ORIGIN).v_d == pytest.approx(0.0, abs=1e-12)
    assert ref.sample(6.0, ORIGIN).finished


def _integral(rate: TimeWarp, t: float, n: int = 2000) -> float:
    """Simpson's rule on du/dt from 0 to t."""
    h = t / n
    total = rate.rates(0.0)[0] + rate.rates(t)[0]
    total += sum((4 if k % 2 else 2) * rate.rates(k * h)[0] for k in range(1, n))
    return total * h / 3.0


@pytest.mark.parametrize(("tau", "tau2", "T"), [(0.5, 0.7, 6.0), (0.6, 0.6, 5.0), (0.5, 0.0, 4.0),
                                                (0.0, 0.0, 4.0), (0.5, 0.7, None), (0.0, 0.9, 3.0),
                                                # k = 1/tau2 - 1/tau = 1 exactly; and a k of about 1e-11, where
                                                # (exp(k t) - 1) / k is mostly rounding and expm1 is not
                                                (1.0, 0.5, 3.0), (1.0, 1.0 + 1e-11, 3.0)])
def test_time_warp_u_is_the_integral_of_its_rate_from_zero(tau: float, tau2: float, T: float | None) -> None:
    """u(0) = 0 and u(t) = the integral of du/dt: a constant or a rate mistaken in the closed
    form shows here even where the derivatives agree (tau = tau2 takes the k = 0 branch)."""
    warp = TimeWarp(tau_s=tau, tau2_s=tau2, duration_s=T)
    assert warp.u(0.0) == pytest.approx(0.0, abs=1e-12)
    for t in (0.3, 1.7, 2.9):
        assert warp.u(t) == pytest.approx(_integral(warp, t), abs=1e-9)
        h = 1e-5
        numeric_ddot = (warp.rates(t + h)[0] - warp.rates(t - h)[0]) / (2 * h)
        assert warp.rates(t)[1] == pytest.approx(numeric_ddot, abs=1e-6)


def test_time_warp_start_ramp_alone() -> None:
    warp = TimeWarp(tau_s=0.4, tau2_s=0.0, duration_s=None)
    assert warp.u(2.0) == pytest.approx(2.0 - 0.4 * (1.0 - math.exp(-5.0)))
    assert warp.rates(0.0) == pytest.approx((0.0, 2.5))
    assert warp.rates(0.4) == pytest.approx((1.0 - math.exp(-1.0), math.exp(-1.0) / 0.4))


def test_trajectory_at_its_end_and_after() -> None:
    ref = Trajectory(Line(1.0, 2.0, 0.6, 1.5), TimeWarp(tau_s=0.0, tau2_s=0.0, duration_s=4.0))
    end = (1.0 + 6.0 * math.cos(0.6), 2.0 + 6.0 * math.sin(0.6), 0.6)
    assert not ref.sample(3.999, ORIGIN).finished
    at_end = ref.sample(4.0, ORIGIN)
    # At T: the limit from before (still moving, no stop ramp), and finished.
    assert at_end.finished and at_end.v_d == pytest.approx(1.5)
    assert pose_tuple(at_end.pose) == pytest.approx(end)
    after = ref.sample(9.0, ORIGIN)
    assert after.finished and after.v_d == 0.0 and after.w_d == 0.0
    assert pose_tuple(after.pose) == pytest.approx(end)
    assert pose_tuple(ref.goal) == pytest.approx(end)
    # Before the start: the start, at rest.
    before = ref.sample(-1.0, ORIGIN)
    assert pose_tuple(before.pose) == pytest.approx((1.0, 2.0, 0.6)) and not before.finished


def test_an_endless_trajectory_has_its_start_as_goal_and_never_finishes() -> None:
    ref = Trajectory(Circle(0.0, 0.0, 2.0, 0.0, 0.5), TimeWarp(tau_s=0.5, tau2_s=0.5, duration_s=None))
    assert pose_tuple(ref.goal) == pytest.approx((2.0, 0.0, math.pi / 2))
    assert not ref.sample(1e4, ORIGIN).finished


def test_a_trajectory_that_leaves_the_finite_numbers_is_refused() -> None:
    ref = Trajectory(NumericCurve(lambda u: 1e306 * u, lambda u: 0.0), NO_RAMPS)
    with pytest.raises(NonFiniteInputError, match="trajectory sample"):
        ref.sample(1000.0, ORIGIN)


@pytest.mark.parametrize(("text", "why"), [("sqrt(u - 1)", "math domain error"), ("1/u", "division by zero"),
                                           ("sin(u, 2)", "takes exactly one argument")])
def test_an_expression_that_fails_at_the_start_of_its_curve_is_refused_by_name(text: str, why: str) -> None:
    with pytest.raises(ValueError, match=rf"^reference\.x: .* cannot be evaluated at u = 0: .*{why}"):
        compile_expression(text, "reference.x")


def test_an_expression_is_evaluated_at_any_u() -> None:
    x = compile_expression("sqrt(u + 1) - u**2 % 3", "reference.x")
    assert x(0.0) == 1.0
    assert x(3.0) == pytest.approx(2.0 - 0.0)
    assert x(1.5) == pytest.approx(math.sqrt(2.5) - 2.25)


# --- waypoint paths -------------------------------------------------------------------------


def constant_speed_path(points: list[tuple[float, float]]) -> WaypointPath:
    return WaypointPath(points, v0_mps=1.0, tau_s=0.0, tau2_m=0.0)  # v_r = 1 m/s throughout


def test_the_desired_point_snaps_to_the_end_within_one_centimetre_and_not_before() -> None:
    assert WaypointPath.END_SNAP_M == 0.01
    path = constant_speed_path([(0.0, 0.0), (3.0, 0.0)])
    path.sample(0.0, ORIGIN)
    near = path.sample(2.985, ORIGIN)  # 1.5 cm left
    assert not near.finished and near.remaining_m == pytest.approx(0.015)
    assert near.pose.x_m == pytest.approx(2.985)
    snapped = path.sample(2.995, ORIGIN)  # 0.5 cm left: at the end
    assert snapped.finished and snapped.remaining_m == 0.0 and snapped.pose.x_m == 3.0


def test_the_robot_reaching_the_end_snaps_the_desired_point_there() -> None:
    path = constant_speed_path([(0.0, 0.0), (3.0, 0.0)])
    path.sample(0.0, ORIGIN)
    behind = path.sample(1.0, Pose2D(2.985, 0.0, 0.0))  # robot 1.5 cm short: no snap
    assert not behind.finished and path.s_d_m == pytest.approx(1.0)
    assert path.s_robot_m == pytest.approx(2.985)
    state = path.sample(1.1, Pose2D(2.995, 0.02, 0.0))  # robot within 1 cm along the path
    assert state.finished and path.s_d_m == 3.0 and state.pose.x_m == 3.0


def test_the_desired_point_moves_at_the_speed_it_had() -> None:
    path = WaypointPath([(0.0, 0.0), (10.0, 0.0)], v0_mps=2.0, tau_s=0.0, tau2_m=0.0)
    assert path.sample(0.0, ORIGIN).v_d == 2.0 and path.s_d_m == 0.0
    path.sample(0.5, ORIGIN)
    assert path.s_d_m == pytest.approx(1.0)
    path.sample(0.5, ORIGIN)  # no time passed: no move
    assert path.s_d_m == pytest.approx(1.0)
    path.sample(0.75, ORIGIN)
    assert path.s_d_m == pytest.approx(1.5)


def test_ramped_speed_is_the_product_of_both_ramps_at_the_robot() -> None:
    path = WaypointPath([(0.0, 0.0), (4.0, 0.0)], v0_mps=1.5, tau_s=0.4, tau2_m=0.6)
    path.sample(0.0, ORIGIN)
    state = path.sample(0.2, Pose2D(3.1, 0.3, 0.0))  # 0.9 m from the stop along the path
    assert state.v_d == pytest.approx(1.5 * (1.0 - math.exp(-0.5)) * (1.0 - math.exp(-1.5)))
    assert state.w_d == 0.0


def test_short_legs_are_all_kept_and_only_repeated_points_dropped() -> None:
    points = [(0.0, 0.0), (0.3, 0.0), (0.3, 0.0), (0.3, 0.2), (1.0, 0.2)]
    path = constant_speed_path(points)
    assert path.length_m == pytest.approx(1.2)
    assert pose_tuple(path.pose_at(0.15)) == pytest.approx((0.15, 0.0, 0.0))
    assert pose_tuple(path.pose_at(0.4)) == pytest.approx((0.3, 0.1, math.pi / 2))
    assert pose_tuple(path.pose_at(0.85)) == pytest.approx((0.65, 0.2, 0.0))
    assert pose_tuple(path.goal) == pytest.approx((1.0, 0.2, 0.0))
    # Clamped outside [0, length].
    assert pose_tuple(path.pose_at(-1.0)) == pytest.approx((0.0, 0.0, 0.0))
    assert pose_tuple(path.pose_at(5.0)) == pytest.approx((1.0, 0.2, 0.0))


def test_a_path_of_two_points_is_a_path() -> None:
    path = constant_speed_path([(1.0, 1.0), (1.0, -1.0)])
    assert path.length_m == 2.0
    assert pose_tuple(path.goal) == pytest.approx((1.0, -1.0, -math.pi / 2))
    path.sample(0.0, Pose2D(1.0, 1.0, 0.0))
    assert pose_tuple(path.sample(0.5, Pose2D(1.0, 1.0, 0.0)).pose) == pytest.approx((1.0, 0.5, -math.pi / 2))


@pytest.mark.parametrize(("points", "message"), [
    ([(0.0, 0.0)], "at least 2 points, got 1"),
    ([], "at least 2 points, got 0"),
    ([(1.0, 2.0), (1.0, 2.0), (1.0, 2.0)], "two distinct points"),
])
def test_paths_without_a_segment_are_refused(points: list[tuple[float, float]], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        constant_speed_path(points)


def test_a_non_finite_waypoint_and_a_non_positive_speed_are_refused() -> None:
    with pytest.raises(NonFiniteInputError, match="waypoint 1"):
        constant_speed_path([(0.0, 0.0), (math.nan, 1.0)])
    for v0 in (0.0, -1.0, math.nan):
        with pytest.raises(ValueError, match="v0_mps must be > 0"):
            WaypointPath([(0.0, 0.0), (1.0, 0.0)], v0_mps=v0, tau_s=0.0, tau2_m=0.0)


def test_reset_starts_the_path_over() -> None:
    path = constant_speed_path([(0.0, 0.0), (3.0, 0.0)])
    path.sample(0.0, ORIGIN)
    path.sample(2.0, Pose2D(1.5, 0.0, 0.0))
    path.reset()
    assert (path.s_d_m, path.s_robot_m) == (0.0, 0.0)
    first = path.sample(5.0, ORIGIN)  # a first sample again: no time has passed on the path
    assert path.s_d_m == 0.0 and not first.finished


def test_the_robot_is_projected_onto_the_segment_it_is_on_and_only_forward() -> None:
    path = constant_speed_path([(0.0, 0.0), (2.0, 0.0), (2.0, 2.0)])
    path.sample(0.0, ORIGIN)
    path.sample(3.0, Pose2D(1.0, 0.0, 0.0))  # the desired point is on the second segment
    path.sample(3.1, Pose2D(2.3, 1.2, 0.0))  # beside the second segment, 1.2 m up it
    assert path.s_robot_m == pytest.approx(3.2)
    path.sample(3.2, Pose2D(1.0, -0.1, 0.0))  # back beside the first segment: the search starts where it was
    assert path.s_robot_m == pytest.approx(2.0)


# --- the rest of a path after a takeover -------------------------------------------------------


def finished_path() -> WaypointPath:
    """A path whose desired point has reached its end (the rover left at the start)."""
    path = WaypointPath([(0.0, 0.0), (3.0, 0.0), (3.0, 2.0)], v0_mps=1.0, tau_s=0.5, tau2_m=0.5)
    states = [path.sample(0.5 * k, ORIGIN) for k in range(40)]
    assert states[-1].finished
    return path


def test_the_rest_of_a_path_from_its_end_is_its_last_centimetre() -> None:
    # A last segment at a slant, (3, 2) to (6, 6): direction (0.6, 0.8).
    path = WaypointPath([(0.0, 0.0), (3.0, 0.0), (3.0, 2.0), (6.0, 6.0)], v0_mps=1.0, tau_s=0.0, tau2_m=0.0)
    for k in range(12):
        path.sample(float(k), ORIGIN)
    rest = path.remaining_from(Pose2D(6.0, 6.0, 0.0))
    assert rest.points == [pytest.approx((6.0 - 0.006, 6.0 - 0.008)), (6.0, 6.0)]
    assert rest.length_m == pytest.approx(0.01)
    assert pose_tuple(rest.goal) == pytest.approx(pose_tuple(path.goal))


@pytest.mark.parametrize("robot", [Pose2D(3.2, 2.5, 0.0), Pose2D(3.0, 2.05, 1.0)])
def test_the_rest_of_a_finished_path_leads_from_the_rover_to_the_end(robot: Pose2D) -> None:
    rest = finished_path().remaining_from(robot)
    assert rest.points == [(robot.x_m, robot.y_m), (3.0, 2.0)]
    assert rest.tau_s == 0.5 and rest.tau2_m == 0.5 and rest.v0_mps == 1.0


@pytest.mark.parametrize("robot", [Pose2D(3.0, 2.0, 0.3), Pose2D(3.0, 1.9996, 0.3), Pose2D(3.0005, 2.0005, 0.3)])
def test_the_rest_of_a_path_from_its_end_is_a_path_that_is_already_done(robot: Pose2D) -> None:
    """A takeover that leaves the rover at the end: nothing is left to track, and resuming
    must not fail. The rest ends where the path ends, with its final heading, and its
    first sample says it is finished."""
    path = finished_path()
    rest = path.remaining_from(robot)
    assert pose_tuple(rest.goal) == pytest.approx(pose_tuple(path.goal))
    assert rest.sample(0.0, robot).finished


def test_the_rest_of_a_path_keeps_the_segments_ahead_of_where_the_rover_was_tracked() -> None:
    path = WaypointPath([(0.0, 0.0), (2.0, 0.0), (2.0, 2.0), (0.0, 2.0)], v0_mps=1.0, tau_s=0.0, tau2_m=0.0)
    path.sample(0.0, ORIGIN)
    path.sample(3.0, Pose2D(2.0, 1.0, 0.0))  # on the second segment
    rest = path.remaining_from(Pose2D(2.5, 1.5, 0.0))
    assert rest.points == [(2.5, 1.5), (2.0, 1.5), (2.0, 2.0), (0.0, 2.0)]
    assert rest.length_m == pytest.approx(0.5 + 0.5 + 2.0)
    # On the path already: the rover's point is not repeated.
    on_path = path.remaining_from(Pose2D(2.0, 1.8, 0.0))
    assert on_path.points == [(2.0, 1.8), (2.0, 2.0), (0.0, 2.0)]


def test_the_robot_is_projected_onto_slanted_segments_off_the_origin() -> None:
    # (1, 2) -> (4, 6) -> (8, 3): two segments of 5 m, directions (0.6, 0.8) and (0.8, -0.6).
    path = constant_speed_path([(1.0, 2.0), (4.0, 6.0), (8.0, 3.0)])
    path.sample(0.0, Pose2D(1.0, 2.0, 0.0))
    path.sample(6.0, Pose2D(1.0, 2.0, 0.0))  # the desired point 1 m into the second segment
    # 2.5 m along the first segment and 0.3 m to its left.
    path.sample(6.01, Pose2D(1.0 + 0.6 * 2.5 - 0.8 * 0.3, 2.0 + 0.8 * 2.5 + 0.6 * 0.3, 0.0))
    assert path.s_robot_m == pytest.approx(2.5)
    # 1.5 m along the second and 0.2 m to its side.
    path.sample(6.02, Pose2D(4.0 + 0.8 * 1.5 + 0.6 * 0.2, 6.0 - 0.6 * 1.5 + 0.8 * 0.2, 0.0))
    assert path.s_robot_m == pytest.approx(6.5)


def test_the_closest_point_is_the_nearer_segment_not_the_later_one() -> None:
    path = constant_speed_path([(0.0, 0.0), (2.0, 0.0), (2.0, 2.0)])
    path.sample(0.0, ORIGIN)
    path.sample(2.5, ORIGIN)  # the desired point on the second segment
    path.sample(2.51, Pose2D(1.0, 0.3, 0.0))  # 0.3 m from the first segment, 1 m from the second
    assert path.s_robot_m == pytest.approx(1.0)
    # Beyond the end of the first segment and beside the second: clamped ends are compared.
    path.sample(2.52, Pose2D(2.4, 0.5, 0.0))
    assert path.s_robot_m == pytest.approx(2.5)


def test_a_robot_as_near_an_earlier_part_of_the_path_as_a_later_one_is_on_the_earlier() -> None:
    """A U-turn: the robot midway between the way out and the way back is on the way out,
    so the path is followed in order."""
    path = constant_speed_path([(0.0, 0.0), (2.0, 0.0), (2.0, 1.0), (0.0, 1.0)])
    path.sample(0.0, ORIGIN)
    path.sample(3.5, ORIGIN)  # the desired point on the way back
    path.sample(3.51, Pose2D(1.0, 0.5, 0.0))
    assert path.s_robot_m == pytest.approx(1.0)
