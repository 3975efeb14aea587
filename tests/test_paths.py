"""References: trajectories with ramps, waypoint polylines, files, expressions."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from service.config import CONFIG_DIR, load_waypoints
from service.tracking.paths import (
    Circle,
    Line,
    TimeWarp,
    Trajectory,
    WaypointPath,
    compile_expression,
    figure_eight,
)
from service.tracking.types import Pose2D

ORIGIN = Pose2D(0.0, 0.0, 0.0)


def test_line_starts_at_rest_and_ramps_to_v0() -> None:
    ref = Trajectory(Line(0.0, 5.0, 0.0, 1.0), TimeWarp(tau_s=0.5, tau2_s=0.0, duration_s=10.0))
    start = ref.sample(0.0, ORIGIN)
    assert start.v_d == 0.0 and start.pose == Pose2D(0.0, 5.0, 0.0)
    assert ref.sample(0.5, ORIGIN).v_d == pytest.approx(1.0 - math.exp(-1.0))
    assert ref.sample(9.0, ORIGIN).v_d == pytest.approx(1.0, abs=1e-6)
    # x_d(t) = t - tau (1 - exp(-t/tau))
    assert ref.sample(2.0, ORIGIN).pose.x_m == pytest.approx(2.0 - 0.5 * (1.0 - math.exp(-4.0)))


def test_trajectory_knows_when_it_is_finished() -> None:
    ref = Trajectory(Line(0.0, 0.0, 0.0, 1.0), TimeWarp(tau_s=0.5, tau2_s=0.0, duration_s=3.0))
    assert not ref.sample(2.99, ORIGIN).finished
    assert ref.sample(3.0, ORIGIN).finished
    after = ref.sample(4.0, ORIGIN)
    # Held at the end: x_d(3) = 3 - tau (1 - exp(-3/tau)) on the line y = 0, heading 0.
    end_x = 3.0 - 0.5 * (1.0 - math.exp(-6.0))
    assert after.finished and after.v_d == 0.0
    assert (after.pose.x_m, after.pose.y_m, after.pose.theta_rad) == pytest.approx((end_x, 0.0, 0.0))
    assert (ref.goal.x_m, ref.goal.y_m, ref.goal.theta_rad) == pytest.approx((end_x, 0.0, 0.0))


def test_time_warp_closed_form_matches_its_rate() -> None:
    warp = TimeWarp(tau_s=0.5, tau2_s=0.7, duration_s=6.0)
    h = 1e-6
    for t in (0.1, 1.0, 3.0, 5.5, 5.99):
        numeric = (warp.u(t + h) - warp.u(t - h)) / (2 * h)
        assert warp.rates(t)[0] == pytest.approx(numeric, abs=1e-6)
    assert warp.rates(6.0)[0] == pytest.approx(0.0, abs=1e-12)  # stops at the end


def test_circle_feed_forward_is_v_and_w() -> None:
    ref = Trajectory(Circle(0.0, 0.0, 1.0, 0.0, 1.0), TimeWarp(tau_s=0.0, tau2_s=0.0, duration_s=None))
    state = ref.sample(1.0, ORIGIN)
    assert state.v_d == pytest.approx(1.0)
    assert state.w_d == pytest.approx(1.0)
    assert state.pose.theta_rad == pytest.approx(1.0 + math.pi / 2)


def test_figure_eight_turns_both_ways() -> None:
    ref = Trajectory(figure_eight(0.0, 0.0, 3.0, 30.0), TimeWarp(0.0, 0.0, None))
    turn_rates = [ref.sample(t, ORIGIN).w_d for t in range(1, 30)]
    assert min(turn_rates) < -0.05 and max(turn_rates) > 0.05
    assert all(math.isfinite(w) for w in turn_rates)


def test_expressions_are_math_only() -> None:
    x = compile_expression("2*sin(0.5*u) + pi", "x")
    assert x(1.0) == pytest.approx(2 * math.sin(0.5) + math.pi)
    with pytest.raises(ValueError, match="unknown name 'open'"):
        compile_expression("open('/etc/passwd')", "reference.x")
    with pytest.raises(ValueError, match="Attribute is not allowed"):
        compile_expression("u.__class__", "reference.y")
    with pytest.raises(ValueError, match="not a valid expression"):
        compile_expression("2*(u", "reference.x")


def test_waypoint_path_heading_jumps_at_corners_and_desired_point_advances() -> None:
    path = WaypointPath([(0.0, 0.0), (2.0, 0.0), (2.0, 2.0)], v0_mps=1.0, tau_s=0.0, tau2_m=0.0)
    assert path.length_m == pytest.approx(4.0)
    assert path.pose_at(1.0) == Pose2D(1.0, 0.0, 0.0)
    corner = path.pose_at(3.0)  # (pytest.approx does not look inside a dataclass: compare tuples)
    assert (corner.x_m, corner.y_m, corner.theta_rad) == pytest.approx((2.0, 1.0, math.pi / 2))
    robot = Pose2D(0.0, 0.0, 0.0)
    path.sample(0.0, robot)
    state = path.sample(1.5, robot)
    assert path.s_d_m == pytest.approx(1.5)
    assert state.pose.theta_rad == 0.0 and state.w_d == 0.0
    state = path.sample(2.5, robot)
    assert state.pose.theta_rad == pytest.approx(math.pi / 2)  # past the corner


def test_waypoint_path_ramps_down_near_the_stop_and_finishes() -> None:
    path = WaypointPath([(0.0, 0.0), (3.0, 0.0)], v0_mps=1.0, tau_s=0.5, tau2_m=0.5)
    assert path.sample(0.0, ORIGIN).v_d == 0.0  # starts at rest
    robot = Pose2D(2.9, 0.0, 0.0)
    speeds = [path.sample(t * 0.01, robot).v_d for t in range(1, 2000)]
    assert speeds[-1] == pytest.approx(1.0 * (1.0 - math.exp(-0.1 / 0.5)) * 1.0, rel=1e-3)
    assert path.sample(20.0, robot).finished
    # At the stop the ramped speed is zero.
    assert path.sample(20.1, Pose2D(3.0, 0.0, 0.0)).v_d == 0.0


def test_overshooting_the_stop_does_not_drive_the_rover_on() -> None:
    path = WaypointPath([(0.0, 0.0), (3.0, 0.0)], v0_mps=1.0, tau_s=0.0, tau2_m=0.5)
    for k in range(400):
        path.sample(k * 0.01, Pose2D(0.0, 0.0, 0.0))
    assert path.sample(4.0, Pose2D(3.4, 0.1, 0.0)).v_d == 0.0


def test_shipped_waypoint_files_load(tmp_path: Path) -> None:
    points = load_waypoints(CONFIG_DIR / "paths" / "paper-discrete.yaml")
    assert points[0] == (5.0, 5.0) and points[-1] == (10.0, 15.0)
    bad = tmp_path / "bad.yaml"
    bad.write_text("frame: local_ned\npoints:\n  - [1, 2]\n  - [nan, 3]\n")
    with pytest.raises(ValueError, match=r"bad.yaml: points\[1\]"):
        load_waypoints(bad)
    bad.write_text("frame: enu\npoints: [[0, 0], [1, 1]]\n")
    with pytest.raises(ValueError, match="frame must be 'local_ned'"):
        load_waypoints(bad)


def test_the_rest_of_a_path_starts_at_the_rover_and_keeps_the_corners_ahead() -> None:
    path = WaypointPath([(0.0, 0.0), (4.0, 0.0), (4.0, 4.0)], v0_mps=1.0, tau_s=0.5, tau2_m=0.5)
    rest = path.remaining_from(Pose2D(2.0, 0.5, 0.0))
    assert rest.points == [(2.0, 0.5), (2.0, 0.0), (4.0, 0.0), (4.0, 4.0)]
    assert rest.goal == path.goal
