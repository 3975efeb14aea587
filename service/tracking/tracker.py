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
from service.tracking.paths import PlannedWaypointPath, Reference, reference_path
from service.tracking.predictor import PredictorParams, lagged_twist, predict_pose
from service.tracking.telemetry import TrackerStep
from service.tracking.types import Pose2D, Twist2D, require_finite, wrap_angle_rad


def predictor_lag_of(reference: Reference) -> float:
    """The actuator lag the pose fed to (3) is predicted over by default: the one a planned waypoint
    path was planned with (``rover.actuator_lag_s``); none for the other references (the paper's
    own, and trajectories)."""
    return reference.limits.actuator_lag_s if isinstance(reference, PlannedWaypointPath) else 0.0


class Tracker:
    def __init__(self, reference: Reference, controller: Controller, limits: RoverLimits,
                 predictor_lag_s: float | None = None) -> None:
        """``predictor_lag_s``: the actuator lag to predict the pose over
        (:mod:`service.tracking.predictor`); None takes :func:`predictor_lag_of`, 0 predicts nothing.
        The baselines that follow the path's geometry themselves are given the measured pose."""
        self.reference = reference
        self.controller = controller
        self.limits = limits
        self.last_command = Twist2D(0.0, 0.0)
        self._last_t_s: float | None = None
        #: The controller when it is a baseline that follows the path's geometry itself.
        self._follower: PathFollower | None = controller if isinstance(controller, PathFollower) else None
        lag_s = predictor_lag_of(reference) if predictor_lag_s is None else predictor_lag_s
        if self._follower is not None:
            lag_s = 0.0
        self.predictor: PredictorParams | None = PredictorParams.of(lag_s) if lag_s > 0.0 else None
        if self.predictor is not None and isinstance(reference, PlannedWaypointPath):
            reference.use_predicted_pose()
        #: The predictor's model of the rover's twist: the commands sent, through the actuator's lag.
        self._v_model_mps = self._w_model_radps = 0.0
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
        # (3) takes the posture the rover will have when this command takes effect.
        control_pose = self._predicted(pose, dt_s) if self.predictor is not None else pose
        desired = self.reference.sample(t_s, control_pose)
        e = local_error(control_pose, desired.pose)
        if self._follower is not None:
            out = self._follower.follow(pose, self.last_command, dt_s)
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
        # The fields in their order (positional: a class called with 22 keywords costs several
        # times as much in CPython, and this runs every step).
        return TrackerStep(
            t_s, dt_s, pose, pose_measured_monotonic_s,
            desired.pose, desired.v_d, desired.w_d,  # desired, v_d_mps, w_d_radps
            e.e_D, e.e_L, e.e_theta,  # e_D_m, e_L_m, e_theta_rad
            out.v_s, out.beta,  # v_s_mps, beta_rad
            out.v_c, out.w_c,  # v_c_raw_mps, w_c_raw_radps
            limited.twist.v_mps, limited.twist.w_radps,  # v_c_mps, w_c_radps
            limited.limited_by, wheels, desired.finished, self.controller.name,
            cross_track_m, corner_outside_m,  # path_cross_track_m, corner_outside_m
        )

    def _predicted(self, pose: Pose2D, dt_s: float) -> Pose2D:
        """The measured pose carried over the actuator's lag by the commands sent
        (:func:`service.tracking.predictor.predict_pose`)."""
        p = self.predictor
        assert p is not None
        u = self.last_command
        self._v_model_mps, self._w_model_radps = lagged_twist(self._v_model_mps, self._w_model_radps, u.v_mps,
                                                              u.w_radps, math.exp(-dt_s / p.lag_s))
        x, y, theta = predict_pose(pose.x_m, pose.y_m, pose.theta_rad, self._v_model_mps, self._w_model_radps,
                                   u.v_mps, u.w_radps, p, math.cos, math.sin)
        return Pose2D(x, y, wrap_angle_rad(theta))
