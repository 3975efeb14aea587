"""The trackers users pick today, as baselines beside (27)-(30): Regulated Pure Pursuit and Stanley.

Both follow the path's geometry (a :class:`service.tracking.geometry.Polyline`) from the
measured pose, not a desired point moving in time; the tracker gives them the reference's path
and the rover's limits act on their commands exactly as on the neurodynamic ones.

- :class:`RegulatedPurePursuit`: Nav2's ``nav2_regulated_pure_pursuit_controller`` (Macenski et
  al., 2023): a lookahead distance scaled with speed (``lookahead_time``, clamped to
  ``[min_lookahead, max_lookahead]``), the pure-pursuit curvature ``2 y / L^2`` to the lookahead
  point, the linear speed regulated by curvature below ``regulated_min_radius`` and on the
  approach to the goal (``heuristics::curvatureConstraint`` and ``approachVelocityConstraint``),
  and rotate-to-heading when the path turns away by more than ``rotate_to_heading_min_angle``.
  Defaults are Nav2's documented ones, except the speed, which is the path's cruise speed.
- :class:`Stanley`: PythonRobotics' ``stanley_controller.py`` (Hoffmann, Thrun et al., 2007):
  steering ``delta = theta_e + atan2(k e_fa, v)`` from the heading error and the cross-track error
  of a front point ``wheelbase`` ahead, clipped to ``max_steer``, turned into a turn rate by the
  bicycle ``w = v tan(delta) / L``; the speed a proportional controller to the cruise speed,
  slowed on the approach to the goal like the pure pursuit's.

Pure, no I/O; gains frozen; ``dt_s`` and the last command passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from service.tracking.control import ControlOutput, LocalError
from service.tracking.geometry import PathTracker, Polyline
from service.tracking.types import Pose2D, Twist2D, wrap_angle_rad


def lookahead_distance_m(speed_mps: float, lookahead_time_s: float, min_m: float, max_m: float) -> float:
    """Nav2 ``getLookAheadDistance``: ``|v| lookahead_time`` clamped to ``[min, max]``."""
    return min(max(abs(speed_mps) * lookahead_time_s, min_m), max_m)


def pure_pursuit_curvature(x_l_m: float, y_l_m: float) -> float:
    """The arc from the robot through the lookahead point ``(x_l, y_l)`` in the robot's frame:
    ``kappa = 2 y_l / L^2`` (Nav2 ``calculateCurvature``)."""
    distance_sq = x_l_m * x_l_m + y_l_m * y_l_m
    return 2.0 * y_l_m / distance_sq if distance_sq > 1e-9 else 0.0


def curvature_constraint_mps(v_mps: float, curvature: float, min_radius_m: float) -> float:
    """Nav2 ``heuristics::curvatureConstraint``: below ``min_radius`` the speed scales with the radius."""
    radius = abs(1.0 / curvature) if curvature != 0.0 else math.inf
    return v_mps * radius / min_radius_m if radius < min_radius_m else v_mps


def approach_velocity_constraint_mps(v_mps: float, remaining_m: float, approach_distance_m: float,
                                     min_approach_mps: float) -> float:
    """Nav2 ``heuristics::approachVelocityConstraint``: within ``approach_distance`` of the goal the
    speed scales with the distance left, down to ``min_approach``."""
    if remaining_m >= approach_distance_m:
        return v_mps
    return min(v_mps, max(v_mps * remaining_m / approach_distance_m, min_approach_mps))


def lookahead_point(path: Polyline, s_robot_m: float, x_m: float, y_m: float,
                    lookahead_m: float) -> tuple[float, float]:
    """The first point of the path past the robot's closest point that is ``lookahead`` from the
    robot (Nav2 ``getLookAheadPoint``, which interpolates the circle's crossing); the goal if none is."""
    step_m = 0.02
    s = s_robot_m
    while s < path.length_m:
        px, py, _ = path.point_at(s)
        if math.hypot(px - x_m, py - y_m) >= lookahead_m:
            return px, py
        s += step_m
    px, py, _ = path.point_at(path.length_m)
    return px, py


def to_robot_frame(pose: Pose2D, x_m: float, y_m: float) -> tuple[float, float]:
    """A point in the robot's frame (x forward, y to the right in NED)."""
    dx, dy = x_m - pose.x_m, y_m - pose.y_m
    c, s = math.cos(pose.theta_rad), math.sin(pose.theta_rad)
    return c * dx + s * dy, -s * dx + c * dy


class PathFollower:
    """A controller that follows a path from the pose (the baselines). The tracker binds the
    reference's path before the first step and calls :meth:`follow` instead of ``step``."""

    name = "path_follower"

    #: The speed to follow at when the parameters give none and the path gives none either.
    DEFAULT_SPEED_MPS = 0.5

    def __init__(self, speed_mps: float | None) -> None:
        self.path: PathTracker | None = None
        self.configured_speed_mps = speed_mps
        self.speed_mps = speed_mps if speed_mps is not None else self.DEFAULT_SPEED_MPS

    def bind(self, path: Polyline, cruise_mps: float | None = None) -> None:
        """Follow ``path``, at the configured speed or else the path's cruise speed."""
        self.path = PathTracker(path)
        if self.configured_speed_mps is None and cruise_mps is not None:
            self.speed_mps = cruise_mps

    def step(self, e: LocalError, v_d: float, w_d: float, dt_s: float) -> ControlOutput:
        raise TypeError(f"{self.name} follows a path: the tracker calls follow(), not step()")

    def follow(self, pose: Pose2D, last: Twist2D, dt_s: float) -> ControlOutput:
        raise NotImplementedError

    def reset(self) -> None:
        if self.path is not None:
            self.path.s_m = None


@dataclass(frozen=True, slots=True)
class RppParams:
    """Nav2's parameters of the same names (their documented defaults); ``desired_linear_vel``
    None follows at the path's cruise speed."""

    desired_linear_vel_mps: float | None = None
    lookahead_time_s: float = 1.5
    min_lookahead_m: float = 0.3
    max_lookahead_m: float = 0.9
    regulated_min_radius_m: float = 0.9
    regulated_min_speed_mps: float = 0.25
    approach_distance_m: float = 0.6
    min_approach_mps: float = 0.05
    rotate_to_heading_min_angle_rad: float = 0.785
    rotate_to_heading_radps: float = 1.8
    goal_tolerance_m: float = 0.05


class RegulatedPurePursuit(PathFollower):
    name = "pure_pursuit"

    def __init__(self, params: RppParams) -> None:
        super().__init__(params.desired_linear_vel_mps)
        self.params = params

    def follow(self, pose: Pose2D, last: Twist2D, dt_s: float) -> ControlOutput:
        assert self.path is not None, "bind() the path first"
        p, path = self.params, self.path.path
        s_robot = self.path.project(pose.x_m, pose.y_m).s_m
        gx, gy, _ = path.point_at(path.length_m)
        to_goal_m = math.hypot(gx - pose.x_m, gy - pose.y_m)
        remaining_m = max(path.length_m - s_robot, 0.0)
        if (to_goal_m < p.goal_tolerance_m and remaining_m < p.max_lookahead_m) or remaining_m <= 1e-3:
            return ControlOutput(0.0, 0.0)  # Nav2's goal checker; or the rover is past the path's end
        lookahead = lookahead_distance_m(last.v_mps, p.lookahead_time_s, p.min_lookahead_m, p.max_lookahead_m)
        x_l, y_l = to_robot_frame(pose, *lookahead_point(path, s_robot, pose.x_m, pose.y_m, lookahead))
        angle_to_path = math.atan2(y_l, x_l)
        if abs(angle_to_path) > p.rotate_to_heading_min_angle_rad:
            # shouldRotateToPath: turn in place toward the lookahead point.
            return ControlOutput(0.0, math.copysign(p.rotate_to_heading_radps, angle_to_path))
        curvature = pure_pursuit_curvature(x_l, y_l)
        v = self.speed_mps
        v = max(curvature_constraint_mps(v, curvature, p.regulated_min_radius_m), min(p.regulated_min_speed_mps, v))
        v = approach_velocity_constraint_mps(v, min(remaining_m, to_goal_m), p.approach_distance_m, p.min_approach_mps)
        return ControlOutput(v, v * curvature)


@dataclass(frozen=True, slots=True)
class StanleyParams:
    """PythonRobotics' names: ``k`` control gain, ``Kp`` speed gain, ``L`` wheelbase, ``max_steer``;
    ``target_speed`` None follows at the path's cruise speed."""

    target_speed_mps: float | None = None
    k: float = 0.5
    Kp: float = 1.0
    wheelbase_m: float = 0.5
    max_steer_rad: float = math.radians(60.0)
    approach_distance_m: float = 0.6
    min_approach_mps: float = 0.05
    goal_tolerance_m: float = 0.05


def stanley_steering(theta_e_rad: float, e_fa_m: float, v_mps: float, k: float, max_steer_rad: float) -> float:
    """``delta = theta_e + atan2(k e_fa, v)``, clipped to ``max_steer`` (PythonRobotics
    ``stanley_control``; ``e_fa`` positive when the path is to the robot's right)."""
    delta = theta_e_rad + math.atan2(k * e_fa_m, max(v_mps, 0.0))
    return min(max(delta, -max_steer_rad), max_steer_rad)


class Stanley(PathFollower):
    name = "stanley"

    def __init__(self, params: StanleyParams) -> None:
        super().__init__(params.target_speed_mps)
        self.params = params

    def follow(self, pose: Pose2D, last: Twist2D, dt_s: float) -> ControlOutput:
        assert self.path is not None, "bind() the path first"
        p, path = self.params, self.path.path
        fx = pose.x_m + p.wheelbase_m * math.cos(pose.theta_rad)
        fy = pose.y_m + p.wheelbase_m * math.sin(pose.theta_rad)
        front = self.path.project(fx, fy)
        gx, gy, _ = path.point_at(path.length_m)
        to_goal_m = math.hypot(gx - pose.x_m, gy - pose.y_m)
        remaining_m = max(path.length_m - front.s_m + p.wheelbase_m, 0.0)
        end_heading = path.headings_rad[-1]
        past_m = (pose.x_m - gx) * math.cos(end_heading) + (pose.y_m - gy) * math.sin(end_heading)
        on_last_leg = front.segment == len(path.lengths_m) - 1
        if (to_goal_m < p.goal_tolerance_m and remaining_m < 2.0 * p.wheelbase_m) or (on_last_leg and past_m >= 0.0):
            return ControlOutput(0.0, 0.0)  # at the goal, or past the path's end
        target = approach_velocity_constraint_mps(self.speed_mps, min(remaining_m, to_goal_m),
                                                  p.approach_distance_m, p.min_approach_mps)
        v = last.v_mps + p.Kp * (target - last.v_mps)  # pid_control, one step of it
        theta_e = wrap_angle_rad(front.heading_rad - pose.theta_rad)
        # The front point's error toward the path: the path is to the right when the point is left of it.
        delta = stanley_steering(theta_e, -front.distance_m, v, p.k, p.max_steer_rad)
        return ControlOutput(v, v * math.tan(delta) / p.wheelbase_m)
