"""The pose predictor over the actuator's lag: its model, its integration, and what it does for tracking."""

from __future__ import annotations

import math

import numpy as np
import pytest

from service.config import ControllerConfig, DaemonConfig
from service.tracking.batch import BatchPredictor
from service.tracking.control import local_error
from service.tracking.limits import RoverLimits
from service.tracking.paths import PlannedWaypointPath, WaypointPath
from service.tracking.predictor import PredictorParams, lagged_twist, predict_pose
from service.tracking.speed_profile import ProfileLimits
from service.tracking.tracker import Tracker, predictor_lag_of
from service.tracking.types import Pose2D
from sim.plant import PlantParams
from sim.scenario import Scenario, run_scenario

LAG_S = 0.4


def predict(x: float, y: float, theta: float, v: float, w: float, u_v: float, u_w: float,
            lag_s: float = LAG_S, horizon_s: float | None = None) -> tuple[float, float, float]:
    return predict_pose(x, y, theta, v, w, u_v, u_w, PredictorParams.of(lag_s, horizon_s), math.cos, math.sin)


def test_a_rover_already_at_its_command_on_a_straight_moves_by_v_times_the_horizon() -> None:
    x, y, theta = predict(1.0, 2.0, math.pi / 2, 0.8, 0.0, 0.8, 0.0)
    assert (x, y, theta) == pytest.approx((1.0, 2.0 + 0.8 * LAG_S, math.pi / 2), abs=1e-12)


def test_a_steady_turn_ends_on_its_circle() -> None:
    v, w = 0.5, 2.0
    x, y, theta = predict(0.0, 0.0, 0.0, v, w, v, w)
    radius, swept = v / w, w * LAG_S
    exact = (radius * math.sin(swept), radius * (1.0 - math.cos(swept)))
    assert theta == pytest.approx(swept, abs=1e-12)
    assert math.dist((x, y), exact) < 1e-3  # midpoint steps of 0.2 rad


def test_from_rest_the_rover_covers_what_the_first_order_lag_lets_it() -> None:
    u = 1.0
    x, _, _ = predict(0.0, 0.0, 0.0, 0.0, 0.0, u, 0.0)
    # integral of u (1 - exp(-s/T)) over [0, H]; with H = T: u T exp(-1).
    assert x == pytest.approx(u * LAG_S * math.exp(-1.0), rel=5e-3)
    # The heading of a turn starting from rest is exact: u_w (H - T (1 - exp(-H/T))).
    _, _, theta = predict(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.5)
    assert theta == pytest.approx(1.5 * LAG_S * math.exp(-1.0), abs=1e-12)


def test_the_model_follows_the_command_through_the_lag() -> None:
    v, w = 0.0, 0.0
    decay = math.exp(-0.01 / LAG_S)
    for k in range(1, 41):
        v, w = lagged_twist(v, w, 1.0, -2.0, decay)
        rise = 1.0 - math.exp(-k * 0.01 / LAG_S)
        assert (v, w) == pytest.approx((rise, -2.0 * rise), rel=1e-9), k


def test_the_position_follows_the_lagging_turn_as_a_fine_integration_does() -> None:
    # The rover at 1 m/s straight, commanded to turn at 2 rad/s: its turn rate rises through the lag.
    x, y, theta = predict(0.0, 0.0, 0.0, 1.0, 0.0, 1.0, 2.0)
    fine_x = fine_y = 0.0
    n = 20_000
    for i in range(n):
        s = (i + 0.5) * LAG_S / n
        heading = 2.0 * s - 2.0 * LAG_S * (1.0 - math.exp(-s / LAG_S))
        fine_x += LAG_S / n * math.cos(heading)
        fine_y += LAG_S / n * math.sin(heading)
    assert theta == pytest.approx(2.0 * LAG_S * math.exp(-1.0), abs=1e-12)
    assert math.dist((x, y), (fine_x, fine_y)) < 1e-3  # 4 midpoint steps (5e-4 off) against 20,000


def test_a_steady_turn_is_summed_at_four_midpoints() -> None:
    # Four midpoint steps of h along a circle sum, in closed form, to v h sin(w H) / (2 sin(w h / 2)).
    v, w = 0.8, 1.5
    x, _, _ = predict(0.0, 0.0, 0.0, v, w, v, w)
    h = LAG_S / 4
    assert x == pytest.approx(v * h * math.sin(w * LAG_S) / (2.0 * math.sin(w * h / 2.0)), rel=1e-12)


def test_a_zero_horizon_predicts_the_measured_pose() -> None:
    assert predict(1.0, 2.0, 0.5, 0.3, 0.2, 1.0, -1.0, horizon_s=0.0) == pytest.approx((1.0, 2.0, 0.5), abs=1e-15)


def test_the_same_functions_on_arrays_give_the_scalar_figures() -> None:
    batch = BatchPredictor(LAG_S, 3)
    batch.v_mps[:], batch.w_radps[:] = [0.2, 0.5, 0.0], [0.0, 1.0, -1.0]
    xs, ys, ths = (np.array([0.0, 1.0, -2.0]), np.array([0.0, 0.5, 3.0]), np.array([0.0, 1.0, -3.0]))
    u_v, u_w = np.array([0.4, 0.5, 1.0]), np.array([0.5, 1.5, 0.0])
    bx, by, bth = batch.predict(xs, ys, ths, u_v, u_w, 0.01)
    for i, (v0, w0) in enumerate([(0.2, 0.0), (0.5, 1.0), (0.0, -1.0)]):
        v, w = lagged_twist(v0, w0, float(u_v[i]), float(u_w[i]), math.exp(-0.01 / LAG_S))
        x, y, th = predict(float(xs[i]), float(ys[i]), float(ths[i]), v, w, float(u_v[i]), float(u_w[i]))
        assert (bx[i], by[i], math.remainder(bth[i] - th, 2 * math.pi)) == pytest.approx((x, y, 0.0), abs=1e-12)


def test_a_lag_that_is_not_positive_is_refused_naming_it() -> None:
    with pytest.raises(ValueError, match=r"actuator lag must be > 0 s, got 0\.0"):
        PredictorParams.of(0.0)
    with pytest.raises(ValueError, match=r"horizon must be >= 0 s, got -1"):
        PredictorParams.of(0.2, -1.0)


ROVER = RoverLimits(max_speed_mps=1.2, max_turn_rate_radps=2.5, max_wheel_speed_radps=15.0, max_accel_mps2=2.0,
                    max_ang_accel_radps2=6.0, wheel_radius_m=0.1, track_width_m=0.5)
#: A loop with 90- and 135-degree corners on short legs (not one of the benchmark's paths).
LOOP = [(0.0, 0.0), (3.0, 0.0), (3.0, 2.0), (1.5, 0.5), (1.5, 3.0)]


def planned(lag_s: float) -> PlannedWaypointPath:
    return PlannedWaypointPath(LOOP, 1.0, 0.5, ProfileLimits.from_rover(ROVER, 1.0, lag_s, 0.04))


def run_loop(lag_s: float, predictor_lag_s: float | None) -> dict[str, float | int | str | None]:
    plant = PlantParams(wheel_radius_m=0.1, track_width_m=0.5, motor_time_constant_s=lag_s,
                        max_wheel_speed_radps=15.0, max_wheel_accel_radps2=25.0, slip_fraction=0.01, slip_std=0.005,
                        encoder_counts_per_rev=4096, encoder_noise_rad=0.0005, seed=11)
    scenario = Scenario(name="loop", reference=planned(lag_s), controller=DaemonConfig().control.controller.build(),
                        limits=ROVER, plant=plant, initial_pose=Pose2D(0.0, 0.0, 0.0), dt_s=0.01, duration_s=60.0,
                        goal_tolerance_m=0.05, odometry=True, predictor_lag_s=predictor_lag_s)
    return run_scenario(scenario).metrics


def test_with_a_slow_actuator_the_predicted_pose_keeps_the_corners_without_swinging() -> None:
    with_predictor, without = run_loop(0.4, None), run_loop(0.4, 0.0)
    print(f"lag 0.4 s: with the predictor {with_predictor}, without {without}")
    xt_with, xt_without = with_predictor["path_cross_track_max_m"], without["path_cross_track_max_m"]
    assert float(xt_with or 0.0) < 0.5 * float(xt_without or 0.0)
    # (Here 2 sign changes about one corner against 3 without: fewer, not yet at most one.)
    assert int(with_predictor["corner_sign_changes_max"] or 0) < int(without["corner_sign_changes_max"] or 0)
    assert float(with_predictor["peak_jerk_mps3"] or 0.0) < 0.2 * float(without["peak_jerk_mps3"] or 0.0)


def test_the_predictor_is_on_for_a_planned_path_and_off_for_the_paper_and_the_baselines() -> None:
    assert predictor_lag_of(planned(0.3)) == 0.3
    tracker = Tracker(planned(0.3), DaemonConfig().control.controller.build(), ROVER)
    assert tracker.predictor is not None and tracker.predictor.lag_s == 0.3
    assert isinstance(tracker.reference, PlannedWaypointPath) and tracker.reference.kappa_ahead_s == 0.0
    pursuit = Tracker(planned(0.3), ControllerConfig(kind="pure_pursuit").build(), ROVER)
    assert pursuit.predictor is None
    assert Tracker(planned(0.0), DaemonConfig().control.controller.build(), ROVER).predictor is None
    # Told no lag to predict over, the planned path keeps leading w_d by its lag itself.
    unpredicted = Tracker(planned(0.3), DaemonConfig().control.controller.build(), ROVER, predictor_lag_s=0.0)
    assert unpredicted.predictor is None
    assert isinstance(unpredicted.reference, PlannedWaypointPath) and unpredicted.reference.kappa_ahead_s == 0.3


def test_the_papers_waypoint_path_predicts_nothing() -> None:
    paper = WaypointPath(LOOP, 1.0, 0.5, 0.5)
    assert predictor_lag_of(paper) == 0.0
    assert Tracker(paper, DaemonConfig().control.controller.build(), ROVER).predictor is None


def test_from_rest_with_nothing_sent_the_predicted_pose_is_the_measured_one() -> None:
    """The predictor's twist model starts at rest: before any command the rover is where it was measured."""
    tracker = Tracker(planned(0.3), DaemonConfig().control.controller.build(), ROVER)
    assert tracker.predictor is not None
    pose = Pose2D(0.2, -0.1, 0.3)
    step = tracker.step(0.0, pose, 0.0)
    e = local_error(pose, step.desired)
    # (equal up to the heading's wrap, which rounds in the last bits)
    assert (step.e_D_m, step.e_L_m, step.e_theta_rad) == pytest.approx((e.e_D, e.e_L, e.e_theta), rel=0.0, abs=1e-12)
