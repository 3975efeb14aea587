"""One tracker step: reference → local error (3) → controller → limits → wheel speeds.

The same object runs in the lock-step scenario runner and in the daemon's
control loop; it does no I/O and keeps no clock of its own: each step is given
the tracking time, and integrates with the measured time since the last step.
"""

from __future__ import annotations

import math

from service.tracking.baselines import PathFollower
from service.tracking.control import Controller, local_error
from service.tracking.geometry import PathTracker
from service.tracking.kinematics import wheel_speeds_from_twist
from service.tracking.limits import RoverLimits, apply_limits
from service.tracking.paths import Reference, reference_path
from service.tracking.telemetry import TrackerStep
from service.tracking.types import Pose2D, Twist2D, require_finite


class Tracker:
    def __init__(self, reference: Reference, controller: Controller, limits: RoverLimits) -> None:
        self.reference = reference
        self.controller = controller
        self.limits = limits
        self.last_command = Twist2D(0.0, 0.0)
        self._last_t_s: float | None = None
        path = reference_path(reference)
        #: The rover's closest point on the path itself, for the cross-track error against it.
        self.path: PathTracker | None = PathTracker(path) if path is not None else None
        if isinstance(controller, PathFollower):
            if path is None:
                raise ValueError(f"{controller.name} follows a path: give it a waypoint path or a trajectory "
                                 "with a duration")
            cruise_mps = getattr(reference, "v0_mps", None)
            controller.bind(path, cruise_mps if isinstance(cruise_mps, float) else None)

    def step(self, t_s: float, pose: Pose2D, pose_measured_monotonic_s: float) -> TrackerStep:
        """Compute the command for tracking time ``t_s`` from the measured ``pose``.

        Raises :class:`service.tracking.types.NonFiniteInputError` for a NaN or infinite
        pose or time, before any state changes: a bad input never becomes a command.
        """
        if not math.isfinite(t_s + pose.x_m + pose.y_m + pose.theta_rad):  # (the check inlined: every step)
            require_finite("tracker step", "t_s x_c y_c theta_c", t_s, pose.x_m, pose.y_m, pose.theta_rad)
        dt_s = 0.0 if self._last_t_s is None else t_s - self._last_t_s
        if dt_s < 0.0:
            raise ValueError(f"tracker step: time went back by {-dt_s:.6f} s")
        desired = self.reference.sample(t_s, pose)
        e = local_error(pose, desired.pose)
        if isinstance(self.controller, PathFollower):
            out = self.controller.follow(pose, self.last_command, dt_s)
        else:
            out = self.controller.step(e, desired.v_d, desired.w_d, dt_s)
        cross_track_m = corner_outside_m = None
        if self.path is not None:
            projection = self.path.project(pose.x_m, pose.y_m)
            cross_track_m = projection.distance_m
            corner = self.path.corner_overshoot_m(projection)
            corner_outside_m = None if corner is None else corner[1]
        limited = apply_limits(out.v_c, out.w_c, self.last_command, dt_s, self.limits)
        wheels = wheel_speeds_from_twist(limited.twist.v_mps, limited.twist.w_radps,
                                         self.limits.wheel_radius_m, self.limits.track_width_m)
        self._last_t_s = t_s
        self.last_command = limited.twist
        return TrackerStep(
            t_s=t_s, dt_s=dt_s, pose=pose, pose_measured_monotonic_s=pose_measured_monotonic_s,
            desired=desired.pose, v_d_mps=desired.v_d, w_d_radps=desired.w_d,
            e_D_m=e.e_D, e_L_m=e.e_L, e_theta_rad=e.e_theta,
            v_s_mps=out.v_s, beta_rad=out.beta,
            v_c_raw_mps=out.v_c, w_c_raw_radps=out.w_c,
            v_c_mps=limited.twist.v_mps, w_c_radps=limited.twist.w_radps,
            limited_by=limited.limited_by, wheels=wheels, finished=desired.finished,
            controller=self.controller.name,
            path_cross_track_m=cross_track_m, corner_outside_m=corner_outside_m,
        )
