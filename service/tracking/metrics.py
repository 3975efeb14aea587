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
#: A cross-track error within this of zero has no sign (encoder and GPS noise are not an oscillation).
SIGN_DEAD_BAND_M = 0.01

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
        # Against the path itself (steps that carry it).
        self.path_count = 0
        self.sum_sq_path = self.max_path = 0.0
        self.corner_overshoot: float | None = None
        self.max_sign_changes = 0
        self._corner_sign = 0
        self._corner_changes = 0
        self.peak_jerk = 0.0
        self._previous_accel: float | None = None

    def add(self, step: TrackerStep) -> None:
        dv_signed = step.v_c_mps - self._previous_v
        dv = abs(dv_signed)
        dw = abs(step.w_c_radps - self._previous_w)
        self.max_dv = max(self.max_dv, dv)
        self.max_dw = max(self.max_dw, dw)
        if step.dt_s > 0.0:
            self.peak_accel = max(self.peak_accel, dv / step.dt_s)
            self.peak_ang_accel = max(self.peak_ang_accel, dw / step.dt_s)
        self._previous_v, self._previous_w = step.v_c_mps, step.w_c_radps
        if step.dt_s > 0.0:
            accel = dv_signed / step.dt_s
            if self._previous_accel is not None:
                self.peak_jerk = max(self.peak_jerk, abs(accel - self._previous_accel) / step.dt_s)
            self._previous_accel = accel
        self.sum_sq_cross += step.e_L_m * step.e_L_m
        self._add_path(step)
        inside = math.hypot(step.e_D_m, step.e_L_m) < self.pos_m and abs(step.e_theta_rad) < self.heading_rad
        if not inside:
            self.settled_since = None
        elif self.settled_since is None:
            self.settled_since = step.t_s
        if self.first is None:
            self.first = step
        self.last = step
        self.count += 1

    def _add_path(self, step: TrackerStep) -> None:
        d = step.path_cross_track_m
        if d is None:
            return
        self.path_count += 1
        self.sum_sq_path += d * d
        self.max_path = max(self.max_path, abs(d))
        if step.corner_outside_m is None:
            self._corner_sign = self._corner_changes = 0
            return
        self.corner_overshoot = max(self.corner_overshoot or 0.0, step.corner_outside_m)
        # Sign changes of the cross-track error near a corner, with a dead band against noise.
        sign = 1 if d > SIGN_DEAD_BAND_M else -1 if d < -SIGN_DEAD_BAND_M else 0
        if sign != 0:
            if self._corner_sign != 0 and sign != self._corner_sign:
                self._corner_changes += 1
                self.max_sign_changes = max(self.max_sign_changes, self._corner_changes)
            self._corner_sign = sign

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
            "lateral_to_desired_rms_m": math.sqrt(self.sum_sq_cross / self.count),
            "path_cross_track_rms_m": math.sqrt(self.sum_sq_path / self.path_count) if self.path_count else None,
            "path_cross_track_max_m": self.max_path if self.path_count else None,
            "corner_overshoot_m": self.corner_overshoot,
            "corner_sign_changes_max": self.max_sign_changes if self.corner_overshoot is not None else None,
            "peak_jerk_mps3": self.peak_jerk,
        }


def tracking_metrics(steps: Sequence[TrackerStep]) -> Metrics:
    """``controller, v0_mps, w0_radps, max_dv_per_step_mps, max_dw_per_step_radps,
    peak_accel_mps2, peak_ang_accel_radps2, settle_time_s, final_pos_error_m,
    rms_cross_track_m, duration_s, steps``.

    Accelerations are per-step changes over the measured ``dt``; steps with
    ``dt = 0`` (the first) count in the per-step changes only.
    ``rms_cross_track_m`` is the RMS of the lateral error ``e_L`` to the moving desired point
    (its name kept from before; ``lateral_to_desired_rms_m`` is the same figure, named for what
    it is). Against the path itself (the polyline or the curve), from the steps that carry it:
    ``path_cross_track_rms_m``, ``path_cross_track_max_m``; ``corner_overshoot_m`` the farthest
    the rover got outside a turn near a corner; ``corner_sign_changes_max`` the most times the
    cross-track error changed sign (beyond a 1 cm dead band) about one corner (0 or 1: no
    oscillation). ``peak_jerk_mps3`` the largest change of the commanded acceleration per second.
    """
    accumulator = MetricsAccumulator()
    for step in steps:
        accumulator.add(step)
    return accumulator.metrics()
