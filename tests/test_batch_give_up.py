"""The batch's early stop of candidates that cannot win a search (``give_up_above_m`` with
``give_up_together``): an id stops on every run of the lock step once one of its runs shows it
cannot be a finalist, and never before."""

from __future__ import annotations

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


def test_a_finished_runs_rms_counts_toward_the_bound() -> None:
    """A ceiling on the long path between the candidate's cross-track max there and that max plus
    half the short path's RMS: alone (or beside a short run whose RMS does not count) it never stops;
    once its short run arrives, max + RMS is above the ceiling and the long run stops."""
    alone = run_batches([run(LONG, 60.0, math.inf, 1)])[0]
    short_alone = run_batches([run(SHORT, 60.0, math.inf, 1)])[0]
    assert short_alone.arrived.all() and alone.arrived.all()
    assert short_alone.steps[0] < alone.steps[0]  # the short run ends first
    ceiling = float(alone.path_cross_track_max_m[0] + 0.5 * short_alone.path_cross_track_rms_m[0])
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
