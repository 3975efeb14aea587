"""The batch simulator against the scalar runner it must repeat, and what it adds over it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.config import CONFIG_DIR, load_waypoints
from service.scenarios import shipped_scenario
from service.tracking.batch import BatchGains
from service.tracking.control import DiscretePathController, NeurodynamicGains, ShuntingParams
from service.tracking.limits import RoverLimits
from service.tracking.paths import PlannedWaypointPath
from service.tracking.speed_profile import ProfileLimits
from service.tracking.types import Pose2D
from sim.batch import BatchPlantParams, BatchRun, batch_limits_of, batch_run_of, run_batch
from sim.plant import PlantParams
from sim.scenario import Scenario, ScenarioResult, run_scenario

SHIPPED = sorted(p.stem for p in (CONFIG_DIR / "scenarios").glob("*.yaml"))
TOLERANCE = 1e-9


def scalar_traces(result: ScenarioResult) -> dict[str, np.ndarray]:
    steps = result.steps
    return {
        "x_m": np.array([s.pose.x_m for s in steps]), "y_m": np.array([s.pose.y_m for s in steps]),
        "theta_rad": np.array([s.pose.theta_rad for s in steps]),
        "true_x_m": np.array([p.x_m for p in result.true_poses]),
        "true_y_m": np.array([p.y_m for p in result.true_poses]),
        "x_d_m": np.array([s.desired.x_m for s in steps]), "y_d_m": np.array([s.desired.y_m for s in steps]),
        "v_d_mps": np.array([s.v_d_mps for s in steps]), "w_d_radps": np.array([s.w_d_radps for s in steps]),
        "v_c_mps": np.array([s.v_c_mps for s in steps]), "w_c_radps": np.array([s.w_c_radps for s in steps]),
    }


def assert_same_run(scalar: ScenarioResult, make: object) -> None:
    assert callable(make)
    batch = run_batch(batch_run_of(make()), record=True)
    n = len(scalar.steps)
    assert int(batch.steps[0]) == n
    assert bool(batch.arrived[0]) == (scalar.ended_by == "arrived")
    for name, expected in scalar_traces(scalar).items():
        got = batch.trace[name][:n, 0]
        worst = float(np.max(np.abs(got - expected)))
        assert worst <= TOLERANCE, f"{name} differs by {worst:.3g}"
    m = scalar.metrics
    for key in ("max_dv_per_step_mps", "max_dw_per_step_radps", "peak_jerk_mps3", "path_cross_track_max_m",
                "path_cross_track_rms_m"):
        assert getattr(batch, key)[0] == pytest.approx(m[key], abs=TOLERANCE), key
    rest = scalar.true_poses[-1]
    goal = make().reference.goal
    assert batch.rest_m[0] == pytest.approx(math.hypot(goal.x_m - rest.x_m, goal.y_m - rest.y_m), abs=TOLERANCE)


@pytest.mark.parametrize("name", SHIPPED)
def test_one_candidate_repeats_the_scalar_run_of_every_shipped_scenario(name: str) -> None:
    assert_same_run(run_scenario(shipped_scenario(name)), lambda: shipped_scenario(name))


def planned_scenario(lag_s: float) -> Scenario:
    """The demo path on the planned profile, a lagging plant with slip and encoder noise, odometry."""
    limits = RoverLimits(max_speed_mps=1.2, max_turn_rate_radps=2.5, max_wheel_speed_radps=15.0,
                         max_accel_mps2=2.0, max_ang_accel_radps2=6.0, wheel_radius_m=0.1, track_width_m=0.5)
    points = load_waypoints(CONFIG_DIR / "paths" / "demo.yaml")
    reference = PlannedWaypointPath(points, 1.0, 0.5, ProfileLimits.from_rover(limits, 1.0, lag_s, 0.05))
    controller = DiscretePathController(NeurodynamicGains(2.0, 6.0, ShuntingParams(5.0, 3.0, 3.0)))
    plant = PlantParams(wheel_radius_m=0.1, track_width_m=0.5, motor_time_constant_s=lag_s,
                        max_wheel_speed_radps=15.0, max_wheel_accel_radps2=25.0, slip_fraction=0.01, slip_std=0.005,
                        encoder_counts_per_rev=4096, encoder_noise_rad=0.0005, seed=3)
    return Scenario(name="planned", reference=reference, controller=controller, limits=limits, plant=plant,
                    initial_pose=Pose2D(*points[0], 0.0), dt_s=0.01, duration_s=60.0, goal_tolerance_m=0.05,
                    odometry=True)


@pytest.mark.parametrize("lag_s", [0.05, 0.4])
def test_one_candidate_repeats_the_scalar_run_on_the_planned_profile(lag_s: float) -> None:
    assert_same_run(run_scenario(planned_scenario(lag_s)), lambda: planned_scenario(lag_s))


def test_each_candidate_of_a_mixed_batch_is_its_own_scalar_run() -> None:
    """Three gain sets on three plants (ideal, lagging, noisy with another seed) in one batch: each
    candidate's figures are those of its scalar run."""
    base = shipped_scenario("realistic-discrete")
    gains = [(2.0, 2.0, 10.0), (3.0, 6.0, 5.0), (1.0, 4.0, 2.0)]
    plants = [PlantParams(), base.plant, PlantParams(**{**_fields(base.plant), "seed": 99,
                                                        "motor_time_constant_s": 0.2})]
    batch = BatchRun(reference=shipped_scenario("realistic-discrete").reference,
                     gains=BatchGains.neuro("discrete", np.array([g[0] for g in gains]),
                                            np.array([g[1] for g in gains]), np.array([g[2] for g in gains]),
                                            np.full(3, 3.0), np.full(3, 3.0)),
                     limits=batch_limits_of(base.limits, 3), plant=BatchPlantParams.of(plants),
                     initial_pose=base.initial_pose, dt_s=base.dt_s, duration_s=base.duration_s,
                     goal_tolerance_m=base.goal_tolerance_m, odometry=base.odometry)
    result = run_batch(batch)
    for i, ((k2, k3, A), plant) in enumerate(zip(gains, plants, strict=True)):
        fresh = shipped_scenario("realistic-discrete")
        scalar = run_scenario(Scenario(
            name="one", reference=fresh.reference,
            controller=DiscretePathController(NeurodynamicGains(k2, k3, ShuntingParams(A, 3.0, 3.0))),
            limits=fresh.limits, plant=plant, initial_pose=fresh.initial_pose, dt_s=fresh.dt_s,
            duration_s=fresh.duration_s, goal_tolerance_m=fresh.goal_tolerance_m, odometry=fresh.odometry))
        assert int(result.steps[i]) == len(scalar.steps)
        assert result.path_cross_track_max_m[i] == pytest.approx(scalar.metrics["path_cross_track_max_m"], abs=1e-9)
        assert result.peak_jerk_mps3[i] == pytest.approx(scalar.metrics["peak_jerk_mps3"], abs=1e-9)
    assert len(set(np.round(result.path_cross_track_max_m, 9))) == 3  # three different runs


def _fields(plant: PlantParams) -> dict[str, float | int]:
    return {name: getattr(plant, name) for name in PlantParams.__dataclass_fields__}


def test_a_candidate_that_blows_up_is_marked_failed_and_stops_counting() -> None:
    """An absurd gain makes a non-finite command: that candidate fails, the others run on."""
    base = shipped_scenario("paper-discrete")
    run = batch_run_of(base, 2)
    huge = BatchGains.neuro("discrete", np.array([2.0, 1e308]), np.array([2.0, 1e308]), np.full(2, 10.0),
                            np.full(2, 3.0), np.full(2, 3.0))
    result = run_batch(BatchRun(**{**run.__dict__, "gains": huge}))
    assert not result.failed[0] and result.arrived[0]
    assert result.failed[1] and not result.arrived[1]
    assert result.steps[1] < result.steps[0]


def test_the_pruned_corner_search_finds_the_scalar_closest_sample() -> None:
    """The batch searches a corner's samples in blocks and falls back to all of them when unsure: it
    must pick the sample the scalar loop picks, for points on, near and far from the curve."""
    from service.tracking.batch import BatchPlannedPath
    from service.tracking.speed_profile import CornerPiece

    reference = planned_scenario(0.05).reference
    assert isinstance(reference, PlannedWaypointPath)
    batch = BatchPlannedPath(reference, 1)
    rng = np.random.default_rng(5)
    corners = [(i, p) for i, p in enumerate(reference.pieces) if isinstance(p, CornerPiece)]
    assert corners
    for index, piece in corners:
        xs, ys = np.array(piece.xs), np.array(piece.ys)
        for spread_m in (0.0, 0.01, 0.3, 5.0):
            picks = rng.integers(0, xs.size, 300)
            px, py = xs[picks] + rng.normal(0, spread_m, 300), ys[picks] + rng.normal(0, spread_m, 300)
            got = batch._closest_sample(index, px, py)
            want = [round(piece.closest_along_m(x, y) / piece.ds_m) for x, y in zip(px, py, strict=True)]
            assert got.tolist() == want


def test_runs_merged_into_one_lock_step_give_each_run_alone() -> None:
    """Three planned paths of different lengths and corner tolerances, each with its own gains,
    start, duration and plant, in one lock step: every figure of every candidate is the one that
    run gives alone (the step only shared, nothing mixed between the runs)."""
    from sim.batch import run_batches

    limits = RoverLimits(max_speed_mps=1.2, max_turn_rate_radps=2.5, max_wheel_speed_radps=15.0,
                         max_accel_mps2=2.0, max_ang_accel_radps2=6.0, wheel_radius_m=0.1, track_width_m=0.5)
    demo = load_waypoints(CONFIG_DIR / "paths" / "demo.yaml")
    routes = [(demo, 0.05, Pose2D(*demo[0], 0.0), 40.0),
              ([(0.0, 0.0), (4.0, 0.0), (4.0, 4.0), (8.0, 4.0)], 0.2, Pose2D(0.0, 0.0, 0.3), 25.0),
              ([(0.0, 0.0), (6.0, 0.0)], 0.1, Pose2D(-1.0, 1.0, 2.0), 30.0)]

    def runs() -> list[BatchRun]:
        made = []
        for i, (points, tolerance, start, duration_s) in enumerate(routes):
            n = 3 + i
            plant = PlantParams(wheel_radius_m=0.1, track_width_m=0.5, motor_time_constant_s=0.05 * (i + 1),
                                max_wheel_speed_radps=15.0, max_wheel_accel_radps2=25.0, slip_fraction=0.01,
                                slip_std=0.005, encoder_counts_per_rev=4096, encoder_noise_rad=0.0005, seed=i + 1)
            made.append(BatchRun(
                reference=PlannedWaypointPath(points, 1.0, 0.5, ProfileLimits.from_rover(limits, 1.0, 0.05, tolerance)),
                gains=BatchGains.neuro("discrete", *(np.exp(np.random.default_rng(10 + i).uniform(0.0, 2.0, n))
                                                     for _ in range(3)), np.full(n, 3.0), np.full(n, 3.0)),
                limits=batch_limits_of(limits, n), plant=BatchPlantParams.of([plant] * n), initial_pose=start,
                dt_s=0.01, duration_s=duration_s, goal_tolerance_m=0.05, odometry=True))
        return made

    merged = run_batches(runs())
    alone = [run_batch(run) for run in runs()]
    for one, together in zip(alone, merged, strict=True):
        assert together.candidate_steps == one.candidate_steps
        for name, value in vars(one).items():
            if isinstance(value, np.ndarray):
                np.testing.assert_array_equal(getattr(together, name), value, err_msg=name)
    assert len({int(r.steps.max()) for r in alone}) == 3  # three runs of different lengths


def test_the_anchored_path_distance_is_the_scalar_trackers_for_walks_that_wander_and_jump() -> None:
    """The distance to the path measures only a row's anchored segments while it cannot have
    left them: for points that creep along, wander off, jump across a self-crossing path and sit
    still, each step's distance and closest point are the scalar PathTracker's."""
    from service.tracking.batch import BatchPathDistance
    from service.tracking.geometry import PathTracker, Polyline
    from service.tune import figure_eight_points

    path = Polyline(figure_eight_points())
    rng = np.random.default_rng(7)
    n, steps = 40, 400
    s0 = rng.uniform(0.0, path.length_m, n)
    points = np.array([path.point_at(s)[:2] for s in s0])
    speed = rng.uniform(0.0, 0.03, n)  # some sit still
    batch = BatchPathDistance(path, n)
    trackers = [PathTracker(path) for _ in range(n)]
    for k in range(steps):
        heading = rng.uniform(-math.pi, math.pi, n)
        points = points + speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=1)
        if k % 97 == 50:  # a jump of a metre or two for some rows
            points[::5] += rng.normal(0.0, 1.5, (len(points[::5]), 2))
        got = batch.distance(points[:, 0].copy(), points[:, 1].copy())
        for i, tracker in enumerate(trackers):
            projection = tracker.project(float(points[i, 0]), float(points[i, 1]))
            assert got[i] == pytest.approx(abs(projection.distance_m), abs=1e-12), (k, i)
            assert batch.s_m[i] == pytest.approx(projection.s_m, abs=1e-12), (k, i)
