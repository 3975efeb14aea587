"""The batch runner: N candidates advanced in lock step, the plant of :mod:`sim.plant` over arrays.

Each candidate is one run of :func:`sim.scenario.run_scenario`: the same reference (its
geometry shared, its state per candidate), its own controller gains, its own rover limits and
its own plant (motor lag, wheel speed and acceleration limits, slip, encoder noise, noise seed).
Every step does for all candidates what the scalar runner does for one: measure the pose (true,
or dead-reckoned from the encoders), run the tracker (:mod:`service.tracking.batch`), hand the
wheel speeds to the plant, advance it. A candidate whose run ends (at rest within the goal
tolerance, or non-finite) stops counting in its figures; the batch ends when all have ended or
the duration runs out.

The noise is Python's own :class:`random.Random` per seed, drawn in the order the scalar plant
draws it and tabulated once per distinct seed, so a seeded candidate repeats the scalar run.
"""

from __future__ import annotations

import math
import random
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from service.tracking.batch import (
    Array,
    BatchController,
    BatchGains,
    BatchLimits,
    BatchPathDistance,
    BatchPlannedPath,
    BatchPredictor,
    BatchReference,
    BoolArray,
    IntArray,
    apply_limits,
    batch_reference,
    integrate_arc,
    local_error,
    twist_from_wheel_speeds,
    wheel_speeds_from_twist,
)
from service.tracking.control import (
    BacksteppingController,
    Controller,
    DiscretePathController,
    NeurodynamicController,
)
from service.tracking.geometry import Polyline
from service.tracking.limits import RoverLimits
from service.tracking.paths import PlannedWaypointPath, Reference, reference_path
from service.tracking.tracker import predictor_lag_of
from service.tracking.types import Pose2D
from sim.plant import PlantParams
from sim.scenario import STOPPED_MPS, STOPPED_RADPS, Scenario


@dataclass(frozen=True)
class BatchPlantParams:
    """:class:`sim.plant.PlantParams` per candidate. ``seed`` indexes the noise of each."""

    wheel_radius_m: float
    track_width_m: float
    motor_time_constant_s: Array
    max_wheel_speed_radps: Array
    max_wheel_accel_radps2: Array
    slip_fraction: Array
    slip_std: Array
    encoder_counts_per_rev: Array
    encoder_noise_rad: Array
    seed: Array

    @staticmethod
    def of(plants: Sequence[PlantParams]) -> BatchPlantParams:
        """One row per candidate from scalar plant parameters (all with the same wheels)."""
        first = plants[0]
        if any(p.wheel_radius_m != first.wheel_radius_m or p.track_width_m != first.track_width_m for p in plants):
            raise ValueError("batch plant: every candidate needs the same wheel radius and track width")

        def column(name: str) -> Array:
            return np.array([float(getattr(p, name)) for p in plants])

        return BatchPlantParams(first.wheel_radius_m, first.track_width_m, column("motor_time_constant_s"),
                                column("max_wheel_speed_radps"), column("max_wheel_accel_radps2"),
                                column("slip_fraction"), column("slip_std"), column("encoder_counts_per_rev"),
                                column("encoder_noise_rad"), column("seed"))


def _gauss_table(seed: int, offset: int, count: int) -> Array:
    rng = random.Random(seed + offset)
    return np.array([rng.gauss(0.0, 1.0) for _ in range(count)])


class BatchPlant:
    """:class:`sim.plant.DiffDrivePlant` for N candidates (no fault injection)."""

    def __init__(self, params: BatchPlantParams, x_m: Array, y_m: Array, theta_rad: Array, n_steps: int) -> None:
        self.p = params
        n = params.seed.size
        self.x_m, self.y_m, self.theta_rad = x_m.copy(), y_m.copy(), theta_rad.copy()
        self.left_radps, self.right_radps = np.zeros(n), np.zeros(n)
        self.left_pos_rad, self.right_pos_rad = np.zeros(n), np.zeros(n)
        self.cmd_left, self.cmd_right = np.zeros(n), np.zeros(n)
        self.ideal = bool(np.all((params.motor_time_constant_s == 0.0) & np.isinf(params.max_wheel_speed_radps)
                                 & np.isinf(params.max_wheel_accel_radps2) & (params.slip_fraction == 0.0)
                                 & (params.slip_std == 0.0)))
        self._ideal_rows = ((params.motor_time_constant_s == 0.0) & np.isinf(params.max_wheel_speed_radps)
                            & np.isinf(params.max_wheel_accel_radps2) & (params.slip_fraction == 0.0)
                            & (params.slip_std == 0.0))
        self._lag = params.motor_time_constant_s > 0.0
        self._trapezoid = self._lag | np.isfinite(params.max_wheel_accel_radps2)
        self._uniform_rows()
        # Noise: unit normals in the scalar plant's draw order, one table per distinct seed.
        seeds = params.seed.astype(np.int64)
        unique, self._seed_row = np.unique(seeds, return_inverse=True)
        slipping = params.slip_std > 0.0
        noisy = params.encoder_noise_rad > 0.0
        self._slip_table = (np.stack([_gauss_table(int(s), 0, 2 * (n_steps + 1)) for s in unique])
                            if slipping.any() else None)
        # Two reads before the first step, then one per step (two wheels each).
        self._encoder_table = (np.stack([_gauss_table(int(s), 1_000_003, 2 * (n_steps + 3)) for s in unique])
                               if noisy.any() else None)
        self._slip_draws = 0
        self._encoder_draws = 0
        #: ``1 - exp(-dt / T)`` of the motor lag, for the step it was worked out for.
        self._lag_factor: tuple[float, Array] | None = None

    def take(self, rows: IntArray) -> None:
        """Keep only these candidates' rows."""
        p = self.p
        self.p = BatchPlantParams(p.wheel_radius_m, p.track_width_m, *(getattr(p, name)[rows] for name in (
            "motor_time_constant_s", "max_wheel_speed_radps", "max_wheel_accel_radps2", "slip_fraction", "slip_std",
            "encoder_counts_per_rev", "encoder_noise_rad", "seed")))
        for name in ("x_m", "y_m", "theta_rad", "left_radps", "right_radps", "left_pos_rad", "right_pos_rad",
                     "cmd_left", "cmd_right", "_ideal_rows", "_lag", "_trapezoid", "_seed_row"):
            setattr(self, name, getattr(self, name)[rows])
        self._lag_factor = None
        self._uniform_rows()

    def _uniform_rows(self) -> None:
        """Which per-candidate choices of the step are the same for every row (most batches: one
        rover), so that its ``np.where`` between the two branches is skipped (it would pick one)."""
        p = self.p
        self._no_ideal_row = not self._ideal_rows.any()
        self._all_lag = bool(self._lag.all())
        self._all_trapezoid = bool(self._trapezoid.all())
        self._all_slip_noisy = bool((p.slip_std > 0.0).all())
        self._all_encoder_noisy = bool((p.encoder_noise_rad > 0.0).all())
        self._all_counted = bool((p.encoder_counts_per_rev > 0).all())

    def set_command(self, left_radps: Array, right_radps: Array) -> None:
        self.cmd_left, self.cmd_right = left_radps, right_radps

    def _next_wheel_speed(self, current: Array, command: Array, dt_s: float) -> Array:
        p = self.p
        command = np.maximum(-p.max_wheel_speed_radps, np.minimum(p.max_wheel_speed_radps, command))
        if self._lag_factor is None or self._lag_factor[0] != dt_s:
            with np.errstate(divide="ignore", invalid="ignore"):
                self._lag_factor = (dt_s, 1.0 - np.exp(-dt_s / p.motor_time_constant_s))
        with np.errstate(invalid="ignore"):
            lagged = current + (command - current) * self._lag_factor[1]
        target = lagged if self._all_lag else np.where(self._lag, lagged, command)
        max_change = p.max_wheel_accel_radps2 * dt_s
        return current + np.maximum(-max_change, np.minimum(max_change, target - current))

    def _slip(self) -> Array:
        p = self.p
        if self._slip_table is None:
            return p.slip_fraction
        z = self._slip_table[self._seed_row, self._slip_draws]
        self._slip_draws += 1
        # random.gauss(mu, sigma) is mu + z * sigma.
        drawn = np.minimum(1.0, np.maximum(0.0, p.slip_fraction + z * p.slip_std))
        return drawn if self._all_slip_noisy else np.where(p.slip_std > 0.0, drawn, p.slip_fraction)

    def step(self, dt_s: float) -> None:
        p = self.p
        R, D_w = p.wheel_radius_m, p.track_width_m
        if self.ideal:
            self.left_pos_rad = self.left_pos_rad + self.cmd_left * dt_s
            self.right_pos_rad = self.right_pos_rad + self.cmd_right * dt_s
            self.left_radps, self.right_radps = self.cmd_left, self.cmd_right
            v, w = twist_from_wheel_speeds(self.cmd_left, self.cmd_right, R, D_w)
            self.x_m, self.y_m, self.theta_rad = integrate_arc(self.x_m, self.y_m, self.theta_rad, v, w, dt_s)
            return
        # (An ideal candidate in a mixed batch takes its command at once, as the scalar plant's own branch.)
        after_left = self._next_wheel_speed(self.left_radps, self.cmd_left, dt_s)
        after_right = self._next_wheel_speed(self.right_radps, self.cmd_right, dt_s)
        if not self._no_ideal_row:
            after_left = np.where(self._ideal_rows, self.cmd_left, after_left)
            after_right = np.where(self._ideal_rows, self.cmd_right, after_right)
        if self._all_trapezoid:
            mean_left, mean_right = 0.5 * (self.left_radps + after_left), 0.5 * (self.right_radps + after_right)
        else:
            mean_left = np.where(self._trapezoid, 0.5 * (self.left_radps + after_left), after_left)
            mean_right = np.where(self._trapezoid, 0.5 * (self.right_radps + after_right), after_right)
        self.left_pos_rad = self.left_pos_rad + mean_left * dt_s
        self.right_pos_rad = self.right_pos_rad + mean_right * dt_s
        self.left_radps, self.right_radps = after_left, after_right
        ground_left = mean_left * (1.0 - self._slip())
        ground_right = mean_right * (1.0 - self._slip())
        v, w = twist_from_wheel_speeds(ground_left, ground_right, R, D_w)
        self.x_m, self.y_m, self.theta_rad = integrate_arc(self.x_m, self.y_m, self.theta_rad, v, w, dt_s)

    def measured_wheel_positions_rad(self) -> tuple[Array, Array]:
        """What the encoders read: with noise, quantised to counts."""
        return self._measure(self.left_pos_rad), self._measure(self.right_pos_rad)

    def _measure(self, position_rad: Array) -> Array:
        p = self.p
        if self._encoder_table is not None:
            z = self._encoder_table[self._seed_row, self._encoder_draws]
            self._encoder_draws += 1
            noisy = position_rad + z * p.encoder_noise_rad
            position_rad = noisy if self._all_encoder_noisy else np.where(p.encoder_noise_rad > 0.0, noisy,
                                                                           position_rad)
        counts = p.encoder_counts_per_rev
        with np.errstate(divide="ignore", invalid="ignore"):
            rad_per_count = 2.0 * math.pi / counts
            quantised = np.round(position_rad / rad_per_count) * rad_per_count
        return quantised if self._all_counted else np.where(counts > 0, quantised, position_rad)


@dataclass(frozen=True)
class BatchRun:
    """N candidates of one run: the reference (built fresh for this batch), the gains, the limits
    and the plant per candidate, the start, the clock."""

    reference: Reference
    gains: BatchGains
    limits: BatchLimits
    plant: BatchPlantParams
    initial_pose: Pose2D
    dt_s: float
    duration_s: float
    goal_tolerance_m: float
    odometry: bool = False
    #: The actuator lag the tracker predicts the pose over; None: the tracker's default
    #: (:func:`service.tracking.tracker.predictor_lag_of`), 0: none.
    predictor_lag_s: float | None = None
    #: A candidate whose cross-track error against the path, plus a floor under the RMS its run will
    #: end with (its squares so far over the most steps it can have), exceeds this stops there, marked
    #: ``gave_up`` with its figures so far: a search that knows no such candidate can win spares the
    #: rest of its run.
    give_up_above_m: float = math.inf
    #: A candidate whose largest per-step change of the speed command (m/s), or whose peak jerk of it
    #: (m/s^3), exceeds this stops there too, marked ``gave_up``: these figures only grow as a run
    #: goes, so a search that bounds them knows at once that the candidate cannot be chosen.
    give_up_dv_above_mps: float = math.inf
    give_up_jerk_above_mps3: float = math.inf
    #: Per candidate, who gives up with it: candidates of the same id (in any run of one lock step,
    #: :func:`run_batches`) give up together, the first time one of them does: once one's cross-track
    #: max plus its RMS floor or the worst cross-track RMS of the id's runs finished so far (where the
    #: ceiling is finite) is above its ceiling (a search's objective of max + RMS is at least that),
    #: once one's dv or jerk is above its bound, or once one fails or times out (the id cannot have
    #: every run arrive).
    give_up_together: IntArray | None = None


@dataclass
class BatchResult:
    """Per candidate: the figures of :func:`service.tracking.metrics.tracking_metrics` that a
    search needs, where and when its run ended; the trajectory when recorded."""

    steps: Array
    arrived: BoolArray
    failed: BoolArray
    end_t_s: Array
    max_dv_per_step_mps: Array
    max_dw_per_step_radps: Array
    peak_accel_mps2: Array
    peak_ang_accel_radps2: Array
    peak_jerk_mps3: Array
    path_cross_track_rms_m: Array
    path_cross_track_max_m: Array
    rest_m: Array
    candidate_steps: int
    #: Recorded per step (when asked): name -> array of shape (steps, N).
    trace: dict[str, Array] = field(default_factory=dict)
    #: Stopped by ``give_up_above_m`` or a dv or jerk bound (neither arrived nor failed); None when
    #: there was no such bound.
    gave_up: BoolArray | None = None


TRACE_NAMES = ("x_m", "y_m", "theta_rad", "true_x_m", "true_y_m", "true_theta_rad", "x_d_m", "y_d_m",
               "theta_d_rad", "v_d_mps", "w_d_radps", "v_c_mps", "w_c_radps")


def run_batch(run: BatchRun, record: bool = False,
              on_progress: Callable[[int, int], None] | None = None,
              should_stop: Callable[[], bool] | None = None) -> BatchResult:
    """Run every candidate to its end (see the module). ``on_progress(step, n_steps)`` is called
    now and then; ``should_stop()`` ends the batch early (the figures so far are returned).
    A candidate gone non-finite is marked failed; its NaNs raise no floating-point warnings."""
    with np.errstate(all="ignore"):
        return _run_batch(run, record, on_progress, should_stop)


#: Once fewer than this fraction of the candidates still run, the arrays drop the ones that ended.
#: In the tune search (candidates stop in droves there) 0.6 left a fifth of its row-steps on rows that
#: had ended; 0.8 took 6-9 % off its CPU time in two interleaved pairs of runs, 0.9 was slower again.
_COMPACT_BELOW = 0.8
_FIGURES = ("steps", "end_t", "max_dv", "max_dw", "peak_a", "peak_aa", "peak_j", "sum_sq", "max_xt", "rest_x",
            "rest_y")


def run_batches(runs: Sequence[BatchRun], on_progress: Callable[[int, int], None] | None = None,
                should_stop: Callable[[], bool] | None = None) -> list[BatchResult]:
    """Several batch runs of one rover (the same step, goal tolerance, pose source, wheels and
    controller law; each its own reference, start, duration and candidates) advanced in one lock
    step: each result is what :func:`run_batch` gives for that run alone, and the cost of a step is
    paid once for all of them. Runs on planned paths share the step; runs on other references
    (section V's path, trajectories) are run one after another."""
    if not runs:
        return []
    first = runs[0]
    shared = all(isinstance(r.reference, PlannedWaypointPath) for r in runs) and all(
        (r.dt_s, r.goal_tolerance_m, r.odometry, r.gains.kind, r.limits.wheel_radius_m, r.limits.track_width_m,
         r.limits.min_turn_radius_m, r.plant.wheel_radius_m, r.plant.track_width_m, _predictor_lag_s(r))
        == (first.dt_s, first.goal_tolerance_m, first.odometry, first.gains.kind, first.limits.wheel_radius_m,
            first.limits.track_width_m, first.limits.min_turn_radius_m, first.plant.wheel_radius_m,
            first.plant.track_width_m, _predictor_lag_s(first)) for r in runs)
    if len(runs) == 1 or not shared:
        results = []
        for r in runs:
            results.append(run_batch(r, on_progress=on_progress, should_stop=should_stop))
            if should_stop is not None and should_stop():
                break
        return results
    with np.errstate(all="ignore"):
        merged = _run_batch(runs, False, on_progress, should_stop)
    results, start = [], 0
    for r in runs:
        rows = slice(start, start + r.gains.n)
        start += r.gains.n
        part: dict[str, Any] = {name: None if value is None else value[rows] for name, value in vars(merged).items()
                                if name not in ("trace", "candidate_steps")}
        results.append(BatchResult(**part, candidate_steps=int(merged.steps[rows].sum())))
    return results


def _predictor_lag_s(run: BatchRun) -> float:
    return predictor_lag_of(run.reference) if run.predictor_lag_s is None else run.predictor_lag_s


def _concatenate(runs: Sequence[BatchRun]) -> tuple[BatchGains, BatchLimits, BatchPlantParams]:
    """The candidates of several runs as one batch's rows."""
    g, lim, p = [r.gains for r in runs], [r.limits for r in runs], [r.plant for r in runs]
    gains = BatchGains(g[0].kind, *(np.concatenate([getattr(x, name) for x in g])
                                     for name in ("k2", "k3", "A", "B", "D", "c1", "c2", "c3")))
    def column(name: str) -> Array:
        return np.concatenate([getattr(x, name) for x in lim])

    limits = BatchLimits(column("max_speed_mps"), column("max_turn_rate_radps"), column("max_wheel_speed_radps"),
                         column("max_accel_mps2"), column("max_ang_accel_radps2"), lim[0].wheel_radius_m,
                         lim[0].track_width_m, lim[0].min_turn_radius_m)
    plant = BatchPlantParams(p[0].wheel_radius_m, p[0].track_width_m, *(np.concatenate([getattr(x, name) for x in p])
                             for name in _PLANT_COLUMNS))
    return gains, limits, plant


_PLANT_COLUMNS = ("motor_time_constant_s", "max_wheel_speed_radps", "max_wheel_accel_radps2", "slip_fraction",
                  "slip_std", "encoder_counts_per_rev", "encoder_noise_rad", "seed")


def _run_batch(runs: BatchRun | Sequence[BatchRun], record: bool, on_progress: Callable[[int, int], None] | None,
               should_stop: Callable[[], bool] | None) -> BatchResult:
    runs = [runs] if isinstance(runs, BatchRun) else list(runs)
    run = runs[0]
    sizes = [r.gains.n for r in runs]
    n = sum(sizes)
    which = np.repeat(np.arange(len(runs)), sizes)
    steps_of_run = [math.floor(r.duration_s / r.dt_s + 1e-9) for r in runs]
    n_steps = max(steps_of_run)
    if len(runs) == 1:
        reference: BatchReference = batch_reference(run.reference, n, run.dt_s, n_steps)
        path = reference_path(run.reference)
        distance = BatchPathDistance(path, n) if path is not None else None
        gains, limits, plant_params = run.gains, run.limits, run.plant
        last_step = None
    else:
        planned = [r.reference for r in runs if isinstance(r.reference, PlannedWaypointPath)]
        assert len(planned) == len(runs), "merged runs are all on planned paths (run_batches checks)"
        reference = BatchPlannedPath(planned, n, which)
        distance = BatchPathDistance([Polyline(r.points) for r in planned], n, which=which)
        gains, limits, plant_params = _concatenate(runs)
        last_step = np.array(steps_of_run)[which]
    goal_x = np.broadcast_to(reference.goal_x_m, (n,)).copy()
    goal_y = np.broadcast_to(reference.goal_y_m, (n,)).copy()
    controller = BatchController(gains)
    lag_s = _predictor_lag_s(run)
    predictor = BatchPredictor(lag_s, n) if lag_s > 0.0 else None
    if predictor is not None and isinstance(reference, BatchPlannedPath):
        reference.kappa_ahead_s = 0.0  # as PlannedWaypointPath.use_predicted_pose
    start_x = np.array([r.initial_pose.x_m for r in runs])[which]
    start_y = np.array([r.initial_pose.y_m for r in runs])[which]
    start_theta = np.array([r.initial_pose.theta_rad for r in runs])[which]
    plant = BatchPlant(plant_params, start_x, start_y, start_theta, n_steps)
    R, D_w = plant_params.wheel_radius_m, plant_params.track_width_m
    odo_x, odo_y, odo_theta = start_x.copy(), start_y.copy(), start_theta.copy()
    last_left, last_right = plant.measured_wheel_positions_rad()

    # Per candidate still in the arrays (``index``: which candidate each row is); ``out``: every candidate.
    index = np.arange(n)
    running = np.ones(n, dtype=bool)
    arrived = np.zeros(n, dtype=bool)
    failed = np.zeros(n, dtype=bool)
    ceiling = np.array([r.give_up_above_m for r in runs])[which]
    dv_ceiling = np.array([r.give_up_dv_above_mps for r in runs])[which]
    jerk_ceiling = np.array([r.give_up_jerk_above_mps3 for r in runs])[which]
    smoothness_bounded = bool(np.isfinite(dv_ceiling).any() or np.isfinite(jerk_ceiling).any())
    gave_up = (np.zeros(n, dtype=bool) if np.isfinite(ceiling).any() or smoothness_bounded else None)
    together: IntArray | None = None
    if gave_up is not None and all(r.give_up_together is not None for r in runs):
        together = np.concatenate([np.asarray(r.give_up_together, dtype=np.int64) for r in runs])
        hopeless = np.zeros(int(together.max()) + 1, dtype=bool)
        #: Per id, the worst cross-track RMS of its runs that arrived (final figures), where it counts.
        finished_rms = np.zeros(hopeless.size)
    f = {name: np.zeros(n) for name in _FIGURES}
    f["rest_x"][:], f["rest_y"][:] = start_x, start_y
    out = {name: value.copy() for name, value in f.items()}
    v_prev, w_prev = np.zeros(n), np.zeros(n)
    accel_prev = np.zeros(n)
    have_accel = False
    trace: dict[str, list[Array]] = {name: [] for name in TRACE_NAMES} if record else {}
    last_t: float | None = None
    done_steps = 0
    #: No run's time is up before this step (the test below is skipped until then).
    time_up_after = -1 if last_step is None else int(last_step.min())
    for k in range(n_steps + 1):
        t_s = k * run.dt_s
        if last_step is not None and k > time_up_after:  # a run whose time is up stops counting
            if together is not None:  # timed out: this id cannot have every run arrive
                hopeless[together[running & (last_step < k)]] = True
            running &= last_step >= k
            later = last_step[last_step >= k]
            time_up_after = int(later.min()) if later.size else n_steps
        dt_s = 0.0 if last_t is None else t_s - last_t
        if run.odometry:
            left, right = plant.measured_wheel_positions_rad()
            d_left, d_right = left - last_left, right - last_right
            odo_x, odo_y, odo_theta = integrate_arc(odo_x, odo_y, odo_theta, 0.5 * R * (d_left + d_right),
                                                    R * (d_left - d_right) / D_w, 1.0)
            last_left, last_right = left, right
            x, y, theta = odo_x, odo_y, odo_theta
        else:
            x, y, theta = plant.x_m, plant.y_m, plant.theta_rad
        # (3) takes the posture predicted over the actuator's lag (service.tracking.tracker).
        x_c, y_c, theta_c = (x, y, theta) if predictor is None else predictor.predict(x, y, theta, v_prev, w_prev, dt_s)
        desired = reference.sample(k, t_s, dt_s, x_c, y_c)
        e_D, e_L, e_theta = local_error(x_c, y_c, theta_c, desired.x_m, desired.y_m, desired.theta_rad)
        v_c_raw, w_c_raw = controller.step(e_D, e_L, e_theta, desired.v_d, desired.w_d, dt_s)
        v_c, w_c = apply_limits(v_c_raw, w_c_raw, v_prev, w_prev, dt_s, limits)
        bad = ~np.isfinite(v_c + w_c + x + y + theta)
        if bad.any():
            failed[index[bad & running]] = True
            if together is not None:
                hopeless[together[bad & running]] = True
            running &= ~bad
            v_c, w_c = np.where(bad, 0.0, v_c), np.where(bad, 0.0, w_c)
        # The figures of service.tracking.metrics, for the candidates still running (the others' are final).
        dv_signed = v_c - v_prev
        dv, dw = np.abs(dv_signed), np.abs(w_c - w_prev)
        np.maximum(f["max_dv"], dv, out=f["max_dv"], where=running)
        np.maximum(f["max_dw"], dw, out=f["max_dw"], where=running)
        if dt_s > 0.0:
            np.maximum(f["peak_a"], dv / dt_s, out=f["peak_a"], where=running)
            np.maximum(f["peak_aa"], dw / dt_s, out=f["peak_aa"], where=running)
            accel = dv_signed / dt_s
            if have_accel:
                np.maximum(f["peak_j"], np.abs(accel - accel_prev) / dt_s, out=f["peak_j"], where=running)
            accel_prev, have_accel = accel, True
        if distance is not None:
            d = distance.distance(x, y)
            np.add(f["sum_sq"], d * d, out=f["sum_sq"], where=running)
            np.maximum(f["max_xt"], d, out=f["max_xt"], where=running)
        if gave_up is not None:
            over = np.zeros(running.size, dtype=bool)
            if distance is not None:
                # A floor under the run's own final RMS: its squares so far over the most steps it can have.
                rms_floor = np.sqrt(f["sum_sq"] / (n_steps + 1 if last_step is None else last_step + 1))
                if together is not None:
                    rms_floor = np.maximum(rms_floor, finished_rms[together])
                over |= f["max_xt"] + rms_floor > ceiling
            if smoothness_bounded:
                over |= (f["max_dv"] > dv_ceiling) | (f["peak_j"] > jerk_ceiling)
            over &= running
            if together is not None:
                hopeless[together[over]] = True
                over = running & hopeless[together]
            gave_up[index[over]] = True
            running &= ~over
        f["steps"] += running
        np.copyto(f["end_t"], t_s, where=running)
        np.copyto(f["rest_x"], plant.x_m, where=running)
        np.copyto(f["rest_y"], plant.y_m, where=running)
        v_prev, w_prev = v_c, w_c
        last_t = t_s
        if record:
            for name, value in zip(TRACE_NAMES, (x, y, theta, plant.x_m, plant.y_m, plant.theta_rad, desired.x_m,
                                                 desired.y_m, desired.theta_rad, desired.v_d, desired.w_d, v_c, w_c),
                                   strict=True):
                trace[name].append(np.where(running, value, np.nan))
        done_steps += int(running.sum())
        # The run ends at rest within the goal tolerance, as the rover measures itself (only a
        # candidate whose reference has finished can).
        ending = running & desired.finished
        if ending.any():
            ground_v, ground_w = twist_from_wheel_speeds(plant.left_radps, plant.right_radps, R, D_w)
            near = np.hypot(reference.goal_x_m - x, reference.goal_y_m - y) < run.goal_tolerance_m
            stopped = ((np.abs(v_c) < STOPPED_MPS) & (np.abs(ground_v) < STOPPED_MPS)
                       & (np.abs(ground_w) < STOPPED_RADPS))
            now_arrived = ending & near & stopped
            arrived[index[now_arrived]] = True
            running &= ~now_arrived
            if together is not None:  # these runs' RMS is final: a floor under their id's objective
                counted = now_arrived & np.isfinite(ceiling)
                if counted.any():
                    np.maximum.at(finished_rms, together[counted],
                                  np.sqrt(f["sum_sq"][counted] / f["steps"][counted]))
        if not running.any() or (should_stop is not None and should_stop()):
            break
        if on_progress is not None and k % 200 == 0:
            on_progress(k, n_steps)
        plant.set_command(*wheel_speeds_from_twist(v_c, w_c, limits.wheel_radius_m, limits.track_width_m))
        plant.step(run.dt_s)
        if not record and running.sum() < _COMPACT_BELOW * running.size:
            # Drop the rows of the candidates that ended: their figures are final.
            for name, value in f.items():
                out[name][index] = value
            rows = np.flatnonzero(running)
            index, running = index[rows], running[rows]
            f = {name: value[rows] for name, value in f.items()}
            v_prev, w_prev, accel_prev = v_prev[rows], w_prev[rows], accel_prev[rows]
            odo_x, odo_y, odo_theta = odo_x[rows], odo_y[rows], odo_theta[rows]
            last_left, last_right = last_left[rows], last_right[rows]
            reference.take(rows)
            controller.take(rows)
            if predictor is not None:
                predictor.take(rows)
            plant.take(rows)
            limits = limits.take(rows)
            ceiling, dv_ceiling, jerk_ceiling = ceiling[rows], dv_ceiling[rows], jerk_ceiling[rows]
            if together is not None:
                together = together[rows]
            if last_step is not None:
                last_step = last_step[rows]
            if distance is not None:
                distance.take(rows)
    for name, value in f.items():
        out[name][index] = value
    rms = np.sqrt(out["sum_sq"] / out["steps"])
    return BatchResult(
        steps=out["steps"], arrived=arrived, failed=failed, end_t_s=out["end_t"], max_dv_per_step_mps=out["max_dv"],
        max_dw_per_step_radps=out["max_dw"], peak_accel_mps2=out["peak_a"], peak_ang_accel_radps2=out["peak_aa"],
        peak_jerk_mps3=out["peak_j"], path_cross_track_rms_m=rms if distance is not None else np.full(n, np.nan),
        path_cross_track_max_m=out["max_xt"] if distance is not None else np.full(n, np.nan),
        rest_m=np.hypot(goal_x - out["rest_x"], goal_y - out["rest_y"]), candidate_steps=done_steps, gave_up=gave_up,
        trace={name: np.array(values) for name, values in trace.items()})


def batch_gains_of(controller: Controller, n: int = 1) -> BatchGains:
    """The gains of a scalar controller, repeated for ``n`` candidates."""
    ones = np.ones(n)
    if isinstance(controller, BacksteppingController):
        k = controller.gains
        return BatchGains.backstepping(k.c1 * ones, k.c2 * ones, k.c3 * ones)
    if isinstance(controller, DiscretePathController | NeurodynamicController):
        g = controller.gains
        kind: Literal["discrete", "neurodynamic"] = ("discrete" if isinstance(controller, DiscretePathController)
                                                     else "neurodynamic")
        return BatchGains.neuro(kind, g.k2 * ones, g.k3 * ones, g.neuron.A * ones, g.neuron.B * ones,
                                g.neuron.D * ones)
    raise TypeError(f"no batch form of the controller {controller.name}")


def batch_limits_of(limits: RoverLimits, n: int = 1) -> BatchLimits:
    """Scalar rover limits, repeated for ``n`` candidates."""
    ones = np.ones(n)
    return BatchLimits(limits.max_speed_mps * ones, limits.max_turn_rate_radps * ones,
                       limits.max_wheel_speed_radps * ones, limits.max_accel_mps2 * ones,
                       limits.max_ang_accel_radps2 * ones, limits.wheel_radius_m, limits.track_width_m,
                       limits.min_turn_radius_m)


def batch_run_of(scenario: Scenario, n: int = 1) -> BatchRun:
    """A scalar scenario as a batch of ``n`` identical candidates (its reference is used as it is:
    give a fresh scenario)."""
    return BatchRun(reference=scenario.reference, gains=batch_gains_of(scenario.controller, n),
                    limits=batch_limits_of(scenario.limits, n), plant=BatchPlantParams.of([scenario.plant] * n),
                    initial_pose=scenario.initial_pose, dt_s=scenario.dt_s, duration_s=scenario.duration_s,
                    goal_tolerance_m=scenario.goal_tolerance_m, odometry=scenario.odometry,
                    predictor_lag_s=scenario.predictor_lag_s)
