"""The offline lock-step scenario runner: controller + reference + plant, no I/O.

Each step: measure the pose (the plant's true pose, or dead reckoning from its
encoders), run the tracker, hand the wheel speeds to the plant, advance the
plant by ``dt``. As fast as the CPU allows; the same tracker as the daemon.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from service.tracking.control import Controller
from service.tracking.kinematics import odometry_update
from service.tracking.limits import RoverLimits
from service.tracking.metrics import Metrics, tracking_metrics
from service.tracking.paths import Reference
from service.tracking.telemetry import TrackerStep
from service.tracking.tracker import Tracker
from service.tracking.types import Pose2D, WheelFeedback, WheelSpeeds
from sim.plant import DiffDrivePlant, PlantParams

#: The rover counts as stopped below these speeds.
STOPPED_MPS = 1e-3
STOPPED_RADPS = 1e-3


@dataclass(frozen=True, slots=True)
class Scenario:
    """One lock-step run, built: the objects a scenario file describes (``service.wiring`` builds
    them from ``config/scenarios/*.yaml``). The reference and controller hold state: one run each."""

    name: str
    reference: Reference
    controller: Controller
    limits: RoverLimits
    plant: PlantParams
    initial_pose: Pose2D
    dt_s: float
    duration_s: float
    goal_tolerance_m: float
    #: Feed the controller the pose dead-reckoned from the plant's encoders instead of the true pose.
    odometry: bool = False
    #: The actuator lag the tracker predicts the pose over; None: the tracker's default
    #: (:func:`service.tracking.tracker.predictor_lag_of`), 0: none.
    predictor_lag_s: float | None = None


@dataclass(frozen=True, slots=True)
class ScenarioResult:
    scenario: Scenario
    steps: list[TrackerStep]
    #: Per step, the plant's wheel speeds, wheel positions and the time: :attr:`feedback`'s makings.
    wheel_states: list[tuple[WheelSpeeds, tuple[float, float], float]]
    true_poses: list[Pose2D]
    metrics: Metrics
    #: Why the run ended: "arrived", "duration" (the configured time ran out).
    ended_by: str

    @property
    def feedback(self) -> list[WheelFeedback]:
        """The wheel feedback a driver would have reported at each step (made when asked: a
        frozen record per step would cost the lock-step run a tenth of its time)."""
        return [WheelFeedback(speeds, left_pos_rad, right_pos_rad, t_s)
                for speeds, (left_pos_rad, right_pos_rad), t_s in self.wheel_states]


def run_scenario(config: Scenario, on_step: Callable[[TrackerStep], None] | None = None) -> ScenarioResult:
    """Run ``config`` to its end; ``on_step`` sees each step as it is made (e.g. a recorder)."""
    reference = config.reference
    tracker = Tracker(reference, config.controller, config.limits, config.predictor_lag_s)
    initial = config.initial_pose
    plant = DiffDrivePlant(config.plant, initial)
    R, D_w = config.plant.wheel_radius_m, config.plant.track_width_m
    goal = reference.goal

    odometry_pose = initial
    last_encoders = plant.measured_wheel_positions_rad()
    steps: list[TrackerStep] = []
    wheel_states: list[tuple[WheelSpeeds, tuple[float, float], float]] = []
    true_poses: list[Pose2D] = []
    n_steps = math.floor(config.duration_s / config.dt_s + 1e-9)
    ended_by = "duration"
    for k in range(n_steps + 1):
        t_s = k * config.dt_s
        if config.odometry:
            encoders = plant.measured_wheel_positions_rad()
            odometry_pose = odometry_update(odometry_pose, encoders[0] - last_encoders[0],
                                            encoders[1] - last_encoders[1], R, D_w)
            last_encoders = encoders
            measured = odometry_pose
        else:
            measured = plant.pose
        step = tracker.step(t_s, measured, t_s)
        steps.append(step)
        true_poses.append(plant.pose)
        wheel_states.append((plant.wheel_speeds, plant.wheel_positions_rad, t_s))
        if on_step is not None:
            on_step(step)
        if step.finished and _arrived(step, measured, plant, goal, config.goal_tolerance_m):
            ended_by = "arrived"
            break
        plant.set_command(step.wheels)
        plant.step(config.dt_s)
    return ScenarioResult(config, steps, wheel_states, true_poses, tracking_metrics(steps), ended_by)


def _arrived(step: TrackerStep, measured: Pose2D, plant: DiffDrivePlant, goal: Pose2D, tolerance_m: float) -> bool:
    """Near the goal as the rover measures itself (what a real rover can know), and at rest."""
    near = math.hypot(goal.x_m - measured.x_m, goal.y_m - measured.y_m) < tolerance_m
    twist = plant.ground_twist
    stopped = abs(step.v_c_mps) < STOPPED_MPS and abs(twist.v_mps) < STOPPED_MPS
    return near and stopped and abs(twist.w_radps) < STOPPED_RADPS
