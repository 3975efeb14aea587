"""Tracking quality: the default tracker against the paper's and the trackers users pick today.

Prints one table. Rows: each path x each tracker, on the realistic skid-steer plant (motor lag
50 ms, wheel speed and acceleration limits, slip, encoder noise, the pose dead-reckoned from the
encoders), then again with a 0.4 s actuator lag. Trackers:

- default:      the daemon's default, (27)-(30) with its tuned gains on the planned reference
                (service/tracking/speed_profile.py), told the rover's actuator lag, the pose predicted
                over it (service/tracking/predictor.py);
- paper-exact:  (27)-(30) with the paper's gains on the reference of section V exactly;
- backstepping: (12)-(13) (c1=10, c2=c3=2) on the planned reference, saturated by the limits, fed
                the measured pose (as the paper's baseline);
- pure-pursuit: Nav2's Regulated Pure Pursuit (its defaults, at the path's cruise speed);
- stanley:      the Stanley controller as in PythonRobotics (k=0.5, a 0.5 m front point).

The rover's limits act on every tracker's commands alike. Columns: cross-track error against
the path itself (RMS, max), the largest overshoot outside a corner's turn, the most sign changes
of the cross-track error about one corner, the time to complete (to at rest within the goal
tolerance; "-" if the run timed out), the rest distance (the true pose at the end to the goal),
the largest per-step dv and dw of the command, the peak jerk of the command. Then, per path with
corners, which tracker has the lowest cross-track max, and the default's peak jerk as a ratio to
backstepping's, both measured in this run.

Run: python bench/bench_tracking.py [--only PATH]
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

from service.config import ControllerConfig, DaemonConfig, RoverConfig, WaypointReference
from service.tracking.control import Controller
from service.tracking.paths import PlannedWaypointPath, Reference, WaypointPath
from service.tracking.speed_profile import ProfileLimits
from service.tracking.types import Pose2D
from service.tune import benchmark_paths
from sim.plant import PlantParams
from sim.scenario import Scenario, run_scenario

DT_S = 0.01
V0_MPS = 1.0
GOAL_TOLERANCE_M = 0.05
#: The daemon's default corner tolerance of the planned profile.
CORNER_TOLERANCE_M = WaypointReference.model_fields["corner_tolerance_m"].default
ROVER = RoverConfig.model_validate({
    "wheel_radius_m": 0.1, "track_width_m": 0.5,
    "limits": {"max_speed_mps": 1.2, "max_turn_rate_radps": 2.5, "max_wheel_speed_mps": 1.5,
               "max_accel_mps2": 2.0, "max_ang_accel_radps2": 6.0}})


def realistic_plant(lag_s: float, seed: int) -> PlantParams:
    R = ROVER.wheel_radius_m
    return PlantParams(wheel_radius_m=R, track_width_m=ROVER.track_width_m, motor_time_constant_s=lag_s,
                       max_wheel_speed_radps=1.5 / R, max_wheel_accel_radps2=2.5 / R, slip_fraction=0.01,
                       slip_std=0.005, encoder_counts_per_rev=4096, encoder_noise_rad=0.0005, seed=seed)


@dataclass(frozen=True)
class BenchPath:
    name: str
    points: list[tuple[float, float]]
    start: Pose2D
    has_corners: bool


#: The benchmark paths with corners (where the lowest cross-track max is the target).
CORNER_PATHS = {"demo-loop", "paper-discrete", "zigzag-90-135"}


#: Paths no target names and nothing was tuned on: a check that what holds on the others holds here.
UNNAMED_PATHS = [
    BenchPath("hairpin-150", [(0.0, 0.0), (5.0, 0.0), (0.67, 2.5)], Pose2D(0.0, 0.0, 0.0), True),
    BenchPath("steps-0.8m", [(0.0, 0.0), (0.8, 0.0), (0.8, 0.8), (1.6, 0.8), (1.6, 1.6), (2.4, 1.6), (2.4, 2.4),
                             (5.0, 2.4)], Pose2D(0.0, 0.0, 0.0), True),
]


def bench_paths() -> list[BenchPath]:
    """The tuner's benchmark set (service.tune), one definition for both, and :data:`UNNAMED_PATHS`."""
    return ([BenchPath(path.name, path.points, path.start, path.name in CORNER_PATHS) for path in benchmark_paths()]
            + UNNAMED_PATHS)


TRACKERS = ["default", "paper-exact", "backstepping", "pure-pursuit", "stanley"]


def build(tracker: str, path: BenchPath, lag_s: float) -> tuple[Reference, Controller]:
    limits = ROVER.rover_limits()
    defaults = DaemonConfig().control.controller
    planned = PlannedWaypointPath(path.points, V0_MPS, 0.5, ProfileLimits.from_rover(
        limits, V0_MPS, actuator_lag_s=lag_s, corner_tolerance_m=CORNER_TOLERANCE_M))
    if tracker == "default":
        return planned, defaults.build()
    if tracker == "paper-exact":
        return WaypointPath(path.points, V0_MPS, 0.5, 0.5), ControllerConfig(
            kind="discrete", A=10.0, B=3.0, D=3.0, k2=2.0, k3=2.0).build()
    if tracker == "backstepping":
        return planned, ControllerConfig(kind="backstepping", c1=10.0, c2=2.0, c3=2.0).build()
    if tracker == "pure-pursuit":
        return planned, ControllerConfig(kind="pure_pursuit", stop_tolerance_m=GOAL_TOLERANCE_M).build()
    return planned, ControllerConfig(kind="stanley", stop_tolerance_m=GOAL_TOLERANCE_M).build()


def run_one(tracker: str, path: BenchPath, lag_s: float, seed: int) -> dict[str, float | int | str | None]:
    reference, controller = build(tracker, path, lag_s)
    # Only the default predicts the pose over the lag; backstepping is the paper's (12)-(13) as is.
    scenario = Scenario(name=f"{path.name}/{tracker}", reference=reference, controller=controller,
                        limits=ROVER.rover_limits(), plant=realistic_plant(lag_s, seed),
                        initial_pose=path.start, dt_s=DT_S, duration_s=120.0,
                        goal_tolerance_m=GOAL_TOLERANCE_M, odometry=True,
                        predictor_lag_s=None if tracker == "default" else 0.0)
    result = run_scenario(scenario)
    m = dict(result.metrics)
    goal, rest = reference.goal, result.true_poses[-1]
    m["rest_m"] = math.hypot(goal.x_m - rest.x_m, goal.y_m - rest.y_m)
    m["complete_s"] = result.steps[-1].t_s if result.ended_by == "arrived" else None
    return m


COLUMNS = [("xt_rms", "path_cross_track_rms_m", 7, 3), ("xt_max", "path_cross_track_max_m", 7, 3),
           ("corner", "corner_overshoot_m", 7, 3), ("sign", "corner_sign_changes_max", 5, 0),
           ("done_s", "complete_s", 7, 1), ("rest_m", "rest_m", 7, 3), ("dv_max", "max_dv_per_step_mps", 7, 4),
           ("dw_max", "max_dw_per_step_radps", 7, 4), ("jerk", "peak_jerk_mps3", 8, 1)]


def cell(value: object, width: int, digits: int) -> str:
    if value is None:
        return f"{'-':>{width}}"
    if isinstance(value, int):
        return f"{value:>{width}d}"
    assert isinstance(value, float)
    return f"{value:>{width}.{digits}f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", help="run only this path")
    args = parser.parse_args()
    paths = [p for p in bench_paths() if args.only in (None, p.name)]
    header = f"{'plant':<10} {'path':<15} {'tracker':<13}" + "".join(f"{t:>{w + 1}}" for t, _, w, _ in COLUMNS)
    print(header)
    print("-" * len(header))
    verdicts: list[str] = []
    for plant_name, lag_s in (("realistic", 0.05), ("lag-0.4s", 0.4)):
        for seed, path in enumerate(paths):
            rows = {tracker: run_one(tracker, path, lag_s, seed) for tracker in TRACKERS}
            for tracker, m in rows.items():
                print(f"{plant_name:<10} {path.name:<15} {tracker:<13}"
                      + "".join(" " + cell(m[key], w, d) for _, key, w, d in COLUMNS))
            if path.has_corners:
                unnamed = "" if path.name in CORNER_PATHS else " (no target)"
                best = min(TRACKERS, key=lambda t: float(rows[t]["path_cross_track_max_m"] or math.inf))
                jerk = float(rows["default"]["peak_jerk_mps3"] or 0.0)
                ratio = float(rows["backstepping"]["peak_jerk_mps3"] or 0.0) / jerk if jerk > 0 else math.inf
                verdicts.append(f"{plant_name:<10} {path.name:<15} lowest cross-track max: {best:<13} "
                                f"backstepping/default peak jerk = {ratio:6.1f}x, default's sign changes "
                                f"{rows['default']['corner_sign_changes_max']}{unnamed}")
        print()
    print("\n".join(verdicts))


if __name__ == "__main__":
    main()
