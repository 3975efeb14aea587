"""Tracking metrics against hand-built step sequences, every answer worked out by hand.

The tuner picks gains from these numbers, so each metric is pinned to its exact
value, not only bounded: a metric computed with ``min`` for ``max``, a dropped
acceleration or a settle threshold off by a metre must fail here.
"""

from __future__ import annotations

import math

import pytest

from service.tracking.metrics import (
    SETTLE_HEADING_RAD,
    SETTLE_POS_M,
    MetricsAccumulator,
    tracking_metrics,
)
from service.tracking.telemetry import TrackerStep
from service.tracking.types import Pose2D, WheelSpeeds


def make_step(t_s: float, dt_s: float, v_mps: float, w_radps: float, *, e_D_m: float = 0.0, e_L_m: float = 0.0,
              e_theta_rad: float = 0.0, pose: Pose2D | None = None, desired: Pose2D | None = None,
              controller: str = "neurodynamic") -> TrackerStep:
    """One step as the tracker records it; only the fields the metrics read matter."""
    return TrackerStep(
        t_s=t_s, dt_s=dt_s, pose=pose or Pose2D(0.0, 0.0, 0.0), pose_measured_monotonic_s=t_s,
        desired=desired or Pose2D(0.0, 0.0, 0.0), v_d_mps=0.0, w_d_radps=0.0,
        e_D_m=e_D_m, e_L_m=e_L_m, e_theta_rad=e_theta_rad, v_s_mps=None, beta_rad=None,
        v_c_raw_mps=v_mps, w_c_raw_radps=w_radps, v_c_mps=v_mps, w_c_radps=w_radps, limited_by=(),
        wheels=WheelSpeeds(0.0, 0.0), finished=False, controller=controller,
    )


# A run of four steps starting at t = 2 s (so a duration from t = 0 would be wrong):
#   t     dt    v     w      dv    dw    dv/dt  dw/dt  e_L
#   2.00  0     0.10  0.00   0.10  0.00  -      -      0.5
#   2.10  0.10  0.40 -0.20   0.30  0.20  3.0    2.0   -0.3
#   2.20  0.10  0.55  0.40   0.15  0.60  1.5    6.0    0.03
#   2.25  0.05  0.30  0.45   0.25  0.05  5.0    1.0    0.0
# max dv 0.30 (second step), max dw 0.60 (third), peak accel 5.0 (fourth: the largest
# change is not the fastest one), peak angular accel 6.0 (third);
# RMS e_L = sqrt((0.25 + 0.09 + 0.0009 + 0) / 4) = sqrt(0.085225); inside the settle band
# (5 cm, 0.05 rad) from the third step on.
RUN = [
    make_step(2.00, 0.00, 0.10, 0.00, e_D_m=1.0, e_L_m=0.5, e_theta_rad=0.2),
    make_step(2.10, 0.10, 0.40, -0.20, e_D_m=0.5, e_L_m=-0.3, e_theta_rad=-0.1),
    make_step(2.20, 0.10, 0.55, 0.40, e_D_m=0.02, e_L_m=0.03, e_theta_rad=0.04),
    make_step(2.25, 0.05, 0.30, 0.45, e_D_m=0.0, e_L_m=0.0, e_theta_rad=0.0,
              pose=Pose2D(1.3, 2.4, 0.0), desired=Pose2D(1.0, 2.0, 0.3)),
]


def test_every_metric_of_a_hand_built_run() -> None:
    m = tracking_metrics(RUN)
    assert m["controller"] == "neurodynamic"
    assert m["v0_mps"] == 0.10
    assert m["w0_radps"] == 0.00
    assert m["max_dv_per_step_mps"] == pytest.approx(0.30, abs=1e-12)
    assert m["max_dw_per_step_radps"] == pytest.approx(0.60, abs=1e-12)
    assert m["peak_accel_mps2"] == pytest.approx(5.0, abs=1e-9)
    assert m["peak_ang_accel_radps2"] == pytest.approx(6.0, abs=1e-9)
    assert m["rms_cross_track_m"] == pytest.approx(math.sqrt(0.085225), abs=1e-12)
    # (0.3, 0.4) from the desired point at the last step: 0.5 m.
    assert m["final_pos_error_m"] == pytest.approx(0.5, abs=1e-12)
    assert m["duration_s"] == pytest.approx(0.25, abs=1e-12)
    assert m["steps"] == 4
    assert m["settle_time_s"] == 2.20


def test_the_first_command_counts_as_a_change_from_rest_but_not_as_an_acceleration() -> None:
    steps = [make_step(0.0, 0.0, 0.8, -0.6), make_step(0.1, 0.1, 0.85, -0.5)]
    m = tracking_metrics(steps)
    assert m["max_dv_per_step_mps"] == pytest.approx(0.8)
    assert m["max_dw_per_step_radps"] == pytest.approx(0.6)
    # Only the second step has a dt: 0.05 / 0.1 and 0.1 / 0.1.
    assert m["peak_accel_mps2"] == pytest.approx(0.5)
    assert m["peak_ang_accel_radps2"] == pytest.approx(1.0)
    assert m["v0_mps"] == 0.8 and m["w0_radps"] == -0.6


def test_a_command_that_never_changes_has_zero_change_and_acceleration() -> None:
    steps = [make_step(0.01 * k, 0.01 if k else 0.0, 0.0, 0.0) for k in range(5)]
    m = tracking_metrics(steps)
    assert m["max_dv_per_step_mps"] == 0.0 and m["max_dw_per_step_radps"] == 0.0
    assert m["peak_accel_mps2"] == 0.0 and m["peak_ang_accel_radps2"] == 0.0
    assert m["rms_cross_track_m"] == 0.0
    assert m["steps"] == 5 and m["duration_s"] == pytest.approx(0.04)


def test_a_zero_dt_step_later_in_the_run_adds_no_acceleration() -> None:
    # A repeated time stamp (dt = 0) with a command change: counted as a change only.
    steps = [make_step(0.0, 0.0, 0.0, 0.0), make_step(0.1, 0.1, 0.1, 0.1), make_step(0.1, 0.0, 0.9, -0.7)]
    m = tracking_metrics(steps)
    assert m["max_dv_per_step_mps"] == pytest.approx(0.8)
    assert m["max_dw_per_step_radps"] == pytest.approx(0.8)
    assert m["peak_accel_mps2"] == pytest.approx(1.0)
    assert m["peak_ang_accel_radps2"] == pytest.approx(1.0)


def test_settle_time_is_the_last_entry_into_the_band_and_stays_none_if_it_is_left() -> None:
    inside = {"e_D_m": 0.03, "e_L_m": 0.02, "e_theta_rad": 0.01}
    outside = {"e_D_m": 0.2, "e_L_m": 0.0, "e_theta_rad": 0.0}
    steps = [make_step(0.0, 0.0, 0.0, 0.0, **outside), make_step(1.0, 1.0, 0.0, 0.0, **inside),
             make_step(2.0, 1.0, 0.0, 0.0, **outside), make_step(3.0, 1.0, 0.0, 0.0, **inside),
             make_step(4.0, 1.0, 0.0, 0.0, **inside)]
    assert tracking_metrics(steps)["settle_time_s"] == 3.0
    assert tracking_metrics(steps[:3])["settle_time_s"] is None  # left the band at the end
    assert tracking_metrics(steps[1:2])["settle_time_s"] == 1.0  # inside from its first step


def test_settle_thresholds_are_five_centimetres_and_fifty_milliradians() -> None:
    assert SETTLE_POS_M == 0.05 and SETTLE_HEADING_RAD == 0.05

    def settle(**errors: float) -> float | int | str | None:
        return tracking_metrics([make_step(0.0, 0.0, 0.0, 0.0, **errors)])["settle_time_s"]

    assert settle(e_D_m=0.049) == 0.0
    assert settle(e_D_m=0.051) is None
    assert settle(e_L_m=-0.051) is None
    # The position error is the distance: 0.04 and 0.04 are each inside, together 5.66 cm is not.
    assert settle(e_D_m=0.04, e_L_m=0.04) is None
    assert settle(e_D_m=0.03, e_L_m=0.03) == 0.0
    # The heading must be inside too, either way.
    assert settle(e_theta_rad=0.049) == 0.0
    assert settle(e_theta_rad=0.051) is None
    assert settle(e_theta_rad=-0.051) is None


def test_settle_band_edges_are_outside() -> None:
    """The band is open: exactly on its edge is not settled (3-4-5: the distance is exact)."""
    accumulator = MetricsAccumulator(pos_m=5.0, heading_rad=0.5)
    accumulator.add(make_step(0.0, 0.0, 0.0, 0.0, e_D_m=3.0, e_L_m=4.0))
    assert accumulator.metrics()["settle_time_s"] is None
    accumulator = MetricsAccumulator(pos_m=5.0, heading_rad=0.5)
    accumulator.add(make_step(0.0, 0.0, 0.0, 0.0, e_theta_rad=0.5))
    assert accumulator.metrics()["settle_time_s"] is None
    accumulator = MetricsAccumulator(pos_m=5.0, heading_rad=0.5)
    accumulator.add(make_step(0.0, 0.0, 0.0, 0.0, e_D_m=3.0, e_L_m=3.9, e_theta_rad=-0.49))
    assert accumulator.metrics()["settle_time_s"] == 0.0


def test_the_accumulator_gives_the_batch_metrics_at_every_point() -> None:
    accumulator = MetricsAccumulator()
    for count, step in enumerate(RUN, start=1):
        accumulator.add(step)
        assert accumulator.metrics() == tracking_metrics(RUN[:count])
    assert accumulator.count == 4


def test_rms_cross_track_uses_the_lateral_error_only() -> None:
    steps = [make_step(0.0, 0.0, 0.0, 0.0, e_D_m=5.0, e_L_m=3.0, e_theta_rad=1.0),
             make_step(1.0, 1.0, 0.0, 0.0, e_D_m=-5.0, e_L_m=-4.0, e_theta_rad=1.0)]
    assert tracking_metrics(steps)["rms_cross_track_m"] == pytest.approx(math.sqrt(12.5))


def test_final_position_error_is_the_distance_at_the_last_step() -> None:
    steps = [make_step(0.0, 0.0, 0.0, 0.0, pose=Pose2D(9.0, 9.0, 0.0), desired=Pose2D(0.0, 0.0, 0.0)),
             make_step(1.0, 1.0, 0.0, 0.0, pose=Pose2D(-1.0, 2.0, 0.0), desired=Pose2D(2.0, 6.0, 1.0))]
    assert tracking_metrics(steps)["final_pos_error_m"] == pytest.approx(5.0)


def test_no_steps_is_an_error_that_says_so() -> None:
    with pytest.raises(ValueError, match="no tracker steps"):
        tracking_metrics([])
    with pytest.raises(ValueError, match="no tracker steps"):
        MetricsAccumulator().metrics()
