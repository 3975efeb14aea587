"""Tracking metrics of a run, from its tracker steps.

The same figures for a simulated scenario, a daemon run and a log reviewed
afterwards. The per-step changes count the first command's change from rest.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from service.tracking.telemetry import TrackerStep

#: A run has settled once the position error stays under this ...
SETTLE_POS_M = 0.05
#: ... and the heading error under this, until the end.
SETTLE_HEADING_RAD = 0.05

Metrics = dict[str, float | int | str | None]


class MetricsAccumulator:
    """The metrics of :func:`tracking_metrics`, updated one step at a time in
    constant memory (a daemon may track for hours)."""

    def __init__(self, pos_m: float = SETTLE_POS_M, heading_rad: float = SETTLE_HEADING_RAD) -> None:
        self.pos_m = pos_m
        self.heading_rad = heading_rad
        self.first: TrackerStep | None = None
        self.last: TrackerStep | None = None
        self.count = 0
        self.max_dv = self.max_dw = self.peak_accel = self.peak_ang_accel = 0.0
        self.sum_sq_cross = 0.0
        self.settled_since: float | None = None
        self._previous_v = self._previous_w = 0.0

    def add(self, step: TrackerStep) -> None:
        dv = abs(step.v_c_mps - self._previous_v)
        dw = abs(step.w_c_radps - self._previous_w)
        self.max_dv = max(self.max_dv, dv)
        self.max_dw = max(self.max_dw, dw)
        if step.dt_s > 0.0:
            self.peak_accel = max(self.peak_accel, dv / step.dt_s)
            self.peak_ang_accel = max(self.peak_ang_accel, dw / step.dt_s)
        self._previous_v, self._previous_w = step.v_c_mps, step.w_c_radps
        self.sum_sq_cross += step.e_L_m * step.e_L_m
        inside = math.hypot(step.e_D_m, step.e_L_m) < self.pos_m and abs(step.e_theta_rad) < self.heading_rad
        if not inside:
            self.settled_since = None
        elif self.settled_since is None:
            self.settled_since = step.t_s
        if self.first is None:
            self.first = step
        self.last = step
        self.count += 1

    def metrics(self) -> Metrics:
        first, last = self.first, self.last
        if first is None or last is None:
            raise ValueError("tracking_metrics: no tracker steps")
        return {
            "controller": first.controller,
            "v0_mps": first.v_c_mps,
            "w0_radps": first.w_c_radps,
            "max_dv_per_step_mps": self.max_dv,
            "max_dw_per_step_radps": self.max_dw,
            "peak_accel_mps2": self.peak_accel,
            "peak_ang_accel_radps2": self.peak_ang_accel,
            "settle_time_s": self.settled_since,
            "final_pos_error_m": math.hypot(last.desired.x_m - last.pose.x_m, last.desired.y_m - last.pose.y_m),
            "rms_cross_track_m": math.sqrt(self.sum_sq_cross / self.count),
            "duration_s": last.t_s - first.t_s,
            "steps": self.count,
        }


def tracking_metrics(steps: Sequence[TrackerStep]) -> Metrics:
    """``controller, v0_mps, w0_radps, max_dv_per_step_mps, max_dw_per_step_radps,
    peak_accel_mps2, peak_ang_accel_radps2, settle_time_s, final_pos_error_m,
    rms_cross_track_m, duration_s, steps``.

    Accelerations are per-step changes over the measured ``dt``; steps with
    ``dt = 0`` (the first) count in the per-step changes only.
    ``rms_cross_track_m`` is the RMS of the lateral error ``e_L``.
    """
    accumulator = MetricsAccumulator()
    for step in steps:
        accumulator.add(step)
    return accumulator.metrics()
