"""The batch's early stop of candidates that cannot win a search (``give_up_above_m`` with
``give_up_together``): an id stops on every run of the lock step once one of its runs shows it
cannot be a finalist, and never before."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from service.tracking.batch import BatchGains
from service.tracking.limits import RoverLimits
from service.tracking.paths import PlannedWaypointPath
from service.tracking.speed_profile import ProfileLimits
from service.tracking.types import Pose2D
from sim.batch import BatchPlantParams, BatchResult, BatchRun, batch_limits_of, run_batches
from sim.plant import PlantParams

LIMITS = RoverLimits(max_speed_mps=1.2, max_turn_rate_radps=2.5, max_wheel_speed_radps=15.0, max_accel_mps2=2.0,
                     max_ang_accel_radps2=6.0, wheel_radius_m=0.1, track_width_m=0.5)
SHORT = [(0.0, 0.0), (3.0, 0.0), (3.0, 2.0)]
LONG = [(0.0, 0.0), (4.0, 0.0), (4.0, 4.0), (8.0, 4.0), (8.0, 0.0)]
N = 3


def run(points: list[tuple[float, float]], duration_s: float, ceiling_m: float, n: int = N) -> BatchRun:
    """The first ``n`` of N candidates (ids 0..n-1) on a planned path, a lagging noisy plant, odometry."""
    plant = PlantParams(wheel_radius_m=0.1, track_width_m=0.5, motor_time_constant_s=0.05, max_wheel_speed_radps=15.0,
                        max_wheel_accel_radps2=25.0, slip_fraction=0.01, slip_std=0.005, encoder_counts_per_rev=4096,
                        encoder_noise_rad=0.0005, seed=2)
    return BatchRun(
        reference=PlannedWaypointPath(points, 1.0, 0.5, ProfileLimits.from_rover(LIMITS, 1.0, 0.05, 0.05)),
        gains=BatchGains.neuro("discrete", np.array([2.0, 5.7, 1.0])[:n], np.array([6.0, 7.1, 2.0])[:n],
                               np.array([5.0, 4.5, 10.0])[:n], np.full(n, 3.0), np.full(n, 3.0)),
        limits=batch_limits_of(LIMITS, n), plant=BatchPlantParams.of([plant] * n), initial_pose=Pose2D(0.0, 0.0, 0.0),
        dt_s=0.01, duration_s=duration_s, goal_tolerance_m=0.05, odometry=True, give_up_above_m=ceiling_m,
        give_up_together=np.arange(n))


def both(short_s: float, ceiling_m: float, long_ceiling_m: float | None = None, n: int = N) -> list[BatchResult]:
    return run_batches([run(SHORT, short_s, ceiling_m, n),
                        run(LONG, 60.0, ceiling_m if long_ceiling_m is None else long_ceiling_m, n)])


def test_nothing_stops_below_every_bound() -> None:
    alone = run_batches([run(LONG, 60.0, math.inf)])[0]
    assert alone.arrived.all()
    short, long_ = both(60.0, 1e9)
    assert short.arrived.all() and long_.arrived.all()
    assert long_.gave_up is not None and not long_.gave_up.any()
    np.testing.assert_array_equal(long_.steps, alone.steps)


def test_a_run_that_times_out_stops_its_id_on_every_run() -> None:
    """2 s is too short for the short path: no candidate can have every run arrive, so each stops on
    the long path too, right after (its figures so far kept), instead of running to its end."""
    alone = run_batches([run(LONG, 60.0, 1e9)])[0]
    short, long_ = both(2.0, 1e9)
    assert not short.arrived.any()
    assert long_.gave_up is not None and long_.gave_up.all() and not long_.arrived.any()
    assert (long_.steps <= 202).all() and (alone.steps > 1000).all()


def own_rms_floor(result: BatchResult, duration_s: float) -> float:
    """The floor the batch puts under a run's final RMS: its squares over the most steps it can have."""
    return float(result.path_cross_track_rms_m[0] * math.sqrt(result.steps[0] / (duration_s / 0.01 + 1)))


def test_a_finished_runs_rms_counts_toward_the_bound() -> None:
    """A ceiling on the long path between the candidate's cross-track max there plus the floor of its
    own RMS and that max plus the short path's RMS: alone (or beside a short run whose RMS does not
    count) it never stops; once its short run arrives, max + RMS is above the ceiling and the long
    run stops."""
    alone = run_batches([run(LONG, 60.0, math.inf, 1)])[0]
    short_alone = run_batches([run(SHORT, 60.0, math.inf, 1)])[0]
    assert short_alone.arrived.all() and alone.arrived.all()
    assert short_alone.steps[0] < alone.steps[0]  # the short run ends first
    own_floor, short_rms = own_rms_floor(alone, 60.0), float(short_alone.path_cross_track_rms_m[0])
    assert own_floor < short_rms
    ceiling = float(alone.path_cross_track_max_m[0]) + 0.5 * (own_floor + short_rms)
    # The same ceiling on both: the short path's max is below it too (nothing stops on a max alone) ...
    assert short_alone.path_cross_track_max_m[0] < ceiling
    short, long_ = both(60.0, ceiling, n=1)
    np.testing.assert_array_equal(short.steps, short_alone.steps)
    assert long_.gave_up is not None
    assert long_.gave_up[0] and long_.steps[0] < alone.steps[0]
    # ... and where the short run does not count (no ceiling of its own: a start far off its path),
    # its RMS is no floor: nothing stops.
    _, counted_not = both(60.0, math.inf, long_ceiling_m=ceiling, n=1)
    assert counted_not.gave_up is not None and not counted_not.gave_up.any()
    np.testing.assert_array_equal(counted_not.steps, alone.steps)


def test_a_runs_own_squares_so_far_count_toward_the_bound() -> None:
    """The RMS a run will end with is at least its squares so far over the most steps it can have: a
    ceiling between the run's cross-track max and that max plus the floor at its end stops it
    before its end, with nothing else to count; a ceiling just above max + floor never does."""
    alone = run_batches([run(LONG, 60.0, math.inf, 1)])[0]
    top = float(alone.path_cross_track_max_m[0])
    floor = own_rms_floor(alone, 60.0)
    stopped = run_batches([run(LONG, 60.0, top + 0.5 * floor, 1)])[0]
    assert stopped.gave_up is not None and stopped.gave_up[0] and stopped.steps[0] < alone.steps[0]
    free = run_batches([run(LONG, 60.0, top + floor + 1e-9, 1)])[0]
    assert free.gave_up is not None and not free.gave_up[0]
    np.testing.assert_array_equal(free.steps, alone.steps)


def test_a_dv_or_jerk_bound_stops_a_candidate_the_step_it_is_passed_and_no_other() -> None:
    """A jerk bound between the candidates' peak jerks: those above it stop (on every run of their
    id) the step their jerk passes it, with the figures they had then; those below run as without
    it. The same for a dv bound."""
    alone = run_batches([run(SHORT, 60.0, math.inf), run(LONG, 60.0, math.inf)])
    assert all(result.arrived.all() for result in alone)
    jerk = np.maximum(alone[0].peak_jerk_mps3, alone[1].peak_jerk_mps3)
    assert len(set(jerk.round(6))) == N  # three different peaks
    for figure, field_name, bound_name in (
            (jerk, "peak_jerk_mps3", "give_up_jerk_above_mps3"),
            (np.maximum(alone[0].max_dv_per_step_mps, alone[1].max_dv_per_step_mps), "max_dv_per_step_mps",
             "give_up_dv_above_mps")):
        if len(set(figure.round(9))) < 2:
            continue  # every candidate at the same dv (the acceleration limit's): nothing to split
        bound = float(np.sort(figure)[1] - 1e-9)  # below the two highest, above the lowest
        bounded = run_batches([dataclasses.replace(run(SHORT, 60.0, math.inf), **{bound_name: bound}),
                               dataclasses.replace(run(LONG, 60.0, math.inf), **{bound_name: bound})])
        above = figure > bound
        assert above.sum() == 2
        for result, free in zip(bounded, alone, strict=True):
            assert result.gave_up is not None
            assert not result.gave_up[~above].any()
            np.testing.assert_array_equal(result.steps[~above], free.steps[~above])
            # A run of a stopped id had either arrived before (as without the bound) or stops with it.
            finished_before = result.arrived & above
            np.testing.assert_array_equal(result.steps[finished_before], free.steps[finished_before])
            stopped = result.gave_up & above
            assert (result.steps[stopped] < free.steps[stopped]).all()
            assert (finished_before | stopped)[above].all()
        assert bounded[0].gave_up is not None and bounded[1].gave_up is not None
        assert (bounded[0].gave_up | bounded[1].gave_up)[above].all()
        # Each stopped candidate's figure passed the bound on the run where it was first passed, there only.
        worst = np.maximum(getattr(bounded[0], field_name), getattr(bounded[1], field_name))
        assert (worst[above] > bound).all()
        np.testing.assert_array_equal(worst[~above], figure[~above])
