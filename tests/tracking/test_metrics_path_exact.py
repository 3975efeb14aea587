"""The metrics against the path itself and the jerk, on hand-built steps, answers by hand.

Path cross-track RMS and max, the overshoot outside a corner, the sign changes of the
cross-track error about one corner (with its 1 cm dead band), and the peak jerk of the
commanded speed.
"""

from __future__ import annotations

import dataclasses
import math

import pytest

from service.tracking.geometry import PathTracker, Polyline
from service.tracking.metrics import SIGN_DEAD_BAND_M, MetricsAccumulator, tracking_metrics
from service.tracking.telemetry import TrackerStep
from service.tracking.types import Pose2D, WheelSpeeds


def make_step(t_s: float, dt_s: float, v_mps: float = 0.0, *, path_m: float | None = None,
              corner_m: float | None = None) -> TrackerStep:
    return TrackerStep(
        t_s=t_s, dt_s=dt_s, pose=Pose2D(0.0, 0.0, 0.0), pose_measured_monotonic_s=t_s,
        desired=Pose2D(0.0, 0.0, 0.0), v_d_mps=0.0, w_d_radps=0.0, e_D_m=0.0, e_L_m=0.0, e_theta_rad=0.0,
        v_s_mps=None, beta_rad=None, v_c_raw_mps=v_mps, w_c_raw_radps=0.0, v_c_mps=v_mps, w_c_radps=0.0,
        limited_by=(), wheels=WheelSpeeds(0.0, 0.0), finished=False, controller="neurodynamic",
        path_cross_track_m=path_m, corner_outside_m=corner_m)


def path_steps(values: list[tuple[float | None, float | None]]) -> list[TrackerStep]:
    return [make_step(0.1 * k, 0.1 if k else 0.0, path_m=d, corner_m=c) for k, (d, c) in enumerate(values)]


# (path cross-track, outside the corner):
#   no path; two steps away from corners; a corner: +, -, (in the dead band), + : two changes;
#   away; another corner: +, - : one change. The farthest outside: 0.2 m.
RUN = [(None, None), (0.3, None), (-0.4, None),
       (0.05, 0.0), (-0.2, 0.2), (0.005, 0.0), (0.3, 0.0),
       (-0.02, None),
       (0.02, 0.1), (-0.02, 0.0)]


def test_every_path_metric_of_a_hand_built_run() -> None:
    m = tracking_metrics(path_steps(RUN))
    squares = [0.09, 0.16, 0.0025, 0.04, 0.000025, 0.09, 0.0004, 0.0004, 0.0004]  # the nine with a path
    assert m["path_cross_track_rms_m"] == pytest.approx(math.sqrt(sum(squares) / 9), abs=1e-12)
    assert m["path_cross_track_max_m"] == pytest.approx(0.4, abs=1e-15)  # the largest magnitude, negative
    assert m["corner_overshoot_m"] == pytest.approx(0.2, abs=1e-15)
    assert m["corner_sign_changes_max"] == 2
    assert m["steps"] == 10


def test_the_accumulator_matches_the_batch_at_every_step() -> None:
    steps = path_steps(RUN)
    accumulator = MetricsAccumulator()
    for count, step in enumerate(steps, start=1):
        accumulator.add(step)
        assert accumulator.metrics() == tracking_metrics(steps[:count])
    assert accumulator.path_count == 9


def test_no_path_gives_none_and_no_corner_gives_none() -> None:
    m = tracking_metrics(path_steps([(None, None), (None, None)]))
    assert m["path_cross_track_rms_m"] is None and m["path_cross_track_max_m"] is None
    assert m["corner_overshoot_m"] is None and m["corner_sign_changes_max"] is None
    m = tracking_metrics(path_steps([(0.5, None), (-0.1, None)]))
    assert m["path_cross_track_rms_m"] == pytest.approx(math.sqrt(0.13))
    assert m["path_cross_track_max_m"] == pytest.approx(0.5)
    assert m["corner_overshoot_m"] is None and m["corner_sign_changes_max"] is None


def test_a_corner_kept_inside_has_zero_overshoot_and_zero_changes() -> None:
    m = tracking_metrics(path_steps([(0.3, 0.0), (0.2, 0.0)]))
    assert m["corner_overshoot_m"] == 0.0
    assert m["corner_sign_changes_max"] == 0
    # One change is a single crossing of the path, not an oscillation.
    m = tracking_metrics(path_steps([(0.3, 0.0), (-0.2, 0.2)]))
    assert (m["corner_overshoot_m"], m["corner_sign_changes_max"]) == (pytest.approx(0.2), 1)


def test_the_dead_band_is_one_centimetre_and_its_edge_has_no_sign() -> None:
    assert SIGN_DEAD_BAND_M == 0.01
    m = tracking_metrics(path_steps([(0.05, 0.0), (-0.01, 0.01), (0.05, 0.0), (0.01, 0.0), (0.05, 0.0)]))
    assert m["corner_sign_changes_max"] == 0
    m = tracking_metrics(path_steps([(-0.05, 0.05), (0.01, 0.0), (-0.05, 0.05)]))
    assert m["corner_sign_changes_max"] == 0
    m = tracking_metrics(path_steps([(-0.05, 0.05), (0.0101, 0.0), (-0.0101, 0.0101)]))
    assert m["corner_sign_changes_max"] == 2


def test_the_count_starts_afresh_at_each_corner() -> None:
    # + - about one corner, away, - + about the next: one change each, never two.
    m = tracking_metrics(path_steps([(0.1, 0.0), (-0.1, 0.1), (-0.1, None), (-0.1, 0.1), (0.1, 0.0)]))
    assert m["corner_sign_changes_max"] == 1
    # The sign seen before leaving a corner is forgotten too: - about one, + about the next.
    m = tracking_metrics(path_steps([(-0.1, 0.1), (0.3, None), (0.1, 0.0)]))
    assert m["corner_sign_changes_max"] == 0
    # A step without a path between two corner steps does not end the corner.
    m = tracking_metrics(path_steps([(0.1, 0.0), (None, None), (-0.1, 0.1)]))
    assert m["corner_sign_changes_max"] == 1


def test_the_overshoot_is_the_largest_outside_over_all_corners() -> None:
    m = tracking_metrics(path_steps([(-0.3, 0.3), (0.0, None), (-0.1, 0.1), (0.2, 0.0)]))
    assert m["corner_overshoot_m"] == pytest.approx(0.3)


def test_overshoot_past_a_90_degree_corner_of_a_hand_built_trajectory() -> None:
    """North 2 m then east 2 m. The rover runs straight on past the corner at (2, 0) to
    (2.3, 0), swings out to the left (the outside of the right turn) and comes back to the
    second leg: its farthest outside is 0.3 m straight past the vertex (then 0.2, 0.1 west of
    the second leg at y = 0.5, 1.0)."""
    tracker = PathTracker(Polyline([(0.0, 0.0), (2.0, 0.0), (2.0, 2.0)]))
    trajectory = [(1.0, 0.0), (1.8, 0.0), (2.3, 0.0), (2.2, 0.5), (2.1, 1.0), (2.0, 1.7), (2.0, 2.0)]
    steps = []
    for k, (x, y) in enumerate(trajectory):
        projection = tracker.project(x, y)
        near = tracker.corner_overshoot_m(projection)
        steps.append(make_step(0.5 * k, 0.5 if k else 0.0, path_m=projection.distance_m,
                               corner_m=None if near is None else near[1]))
    assert [s.corner_outside_m for s in steps] == [
        pytest.approx(0.0), pytest.approx(0.0), pytest.approx(0.3), pytest.approx(0.2), pytest.approx(0.1), None, None]
    m = tracking_metrics(steps)
    assert m["corner_overshoot_m"] == pytest.approx(0.3)
    assert m["path_cross_track_max_m"] == pytest.approx(0.3)
    assert m["path_cross_track_rms_m"] == pytest.approx(math.sqrt((0.09 + 0.04 + 0.01) / 7))
    assert m["corner_sign_changes_max"] == 0


def test_peak_jerk_of_a_hand_built_command_sequence() -> None:
    # v:      0    0.1   0.3   0.2   0.2
    # dt:     0    0.1   0.1   0.1   0.05
    # accel:  -    1.0   2.0  -1.0   0.0
    # jerk:   -    -     10    30    20      -> 30 (from a signed acceleration: 2 -> -1)
    steps = [make_step(0.0, 0.0, 0.0), make_step(0.1, 0.1, 0.1), make_step(0.2, 0.1, 0.3),
             make_step(0.3, 0.1, 0.2), make_step(0.35, 0.05, 0.2)]
    assert tracking_metrics(steps)["peak_jerk_mps3"] == pytest.approx(30.0, abs=1e-9)
    # Without the sign flip the largest is the last one, over its own (short) dt.
    steps = [make_step(0.0, 0.0, 0.0), make_step(0.1, 0.1, 0.1), make_step(0.2, 0.1, 0.2),
             make_step(0.25, 0.05, 0.2)]
    assert tracking_metrics(steps)["peak_jerk_mps3"] == pytest.approx(20.0, abs=1e-9)


def test_jerk_needs_two_accelerations_and_skips_zero_dt_steps() -> None:
    # One acceleration (the first step has no dt): no jerk, however large.
    assert tracking_metrics([make_step(0.0, 0.0, 0.0), make_step(0.1, 0.1, 0.9)])["peak_jerk_mps3"] == 0.0
    # A first step with a dt gives the first acceleration: 2.0, then 0.0: jerk 20.
    assert tracking_metrics([make_step(0.1, 0.1, 0.2), make_step(0.2, 0.1, 0.2)])["peak_jerk_mps3"] == (
        pytest.approx(20.0))
    # A repeated time stamp changes the command (counted as a step change) but is no
    # acceleration: the accelerations are 1.0 and 1.0 ((0.6 - 0.5) / 0.1): no jerk.
    steps = [make_step(0.0, 0.0, 0.0), make_step(0.1, 0.1, 0.1), make_step(0.1, 0.0, 0.5), make_step(0.2, 0.1, 0.6)]
    assert tracking_metrics(steps)["peak_jerk_mps3"] == pytest.approx(0.0, abs=1e-9)
    # A constant speed after a first step from rest (4.0, then 0.0): the jump counts once, 40.
    assert tracking_metrics([make_step(0.1 * k, 0.1, 0.4) for k in range(4)])["peak_jerk_mps3"] == (
        pytest.approx(40.0))


def test_the_lateral_rms_to_the_desired_point_is_apart_from_the_path_figures() -> None:
    # e_L 0.3 and -0.4 to the desired point, path cross-track 0.1 and 0.1: sqrt(0.125) and 0.1.
    steps = [dataclasses.replace(make_step(0.0, 0.0, path_m=0.1), e_L_m=0.3),
             dataclasses.replace(make_step(0.1, 0.1, path_m=-0.1), e_L_m=-0.4)]
    m = tracking_metrics(steps)
    assert m["lateral_to_desired_rms_m"] == pytest.approx(math.sqrt(0.125))
    assert m["rms_cross_track_m"] == pytest.approx(math.sqrt(0.125))
    assert m["path_cross_track_rms_m"] == pytest.approx(0.1)
