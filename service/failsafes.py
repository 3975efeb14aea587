"""Every condition that ends tracking other than the path itself, checked once per control cycle.

In order of precedence: a device fault (a takeover when the actuator says so), no pose, a stale pose,
a wheel that does not follow its command, a failed recorder when so configured. After each tracker
step: no progress (:class:`ProgressWatch`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from drivers.interfaces import Actuator, PoseSource
from service.config import DaemonConfig
from service.sinks import Telemetry
from service.tracking.kinematics import wheel_speeds_from_twist
from service.tracking.telemetry import TrackerStep
from service.tracking.types import Pose2D, PoseSample, Twist2D, wrap_angle_rad


@dataclass(frozen=True)
class Ending:
    """Why tracking ended: ``kind`` is finished, stop_request, failsafe, takeover or internal
    (an exception from a part of the daemon)."""

    cause: str
    kind: str


class FailsafeMonitor:
    def __init__(self, config: DaemonConfig, pose_source: PoseSource, actuator: Actuator, telemetry: Telemetry,
                 last_command: Callable[[], Twist2D]) -> None:
        self.config = config
        self.pose_source = pose_source
        self.actuator = actuator
        self.telemetry = telemetry
        self.last_command = last_command
        self._wheel_off_since: float | None = None

    def check(self, now: float, sample: PoseSample | None) -> Ending | None:
        """The first failsafe condition that holds at ``now``, or None."""
        actuator_fault, pose_fault = self.actuator.fault(), self.pose_source.fault()
        if actuator_fault is not None or pose_fault is not None:
            # Both are named when both are up (an autopilot reboot is also a mode change).
            causes = [f"{self.pose_source.name}: {pose_fault.cause}" if pose_fault else "",
                      f"{self.actuator.name}: {actuator_fault.cause}" if actuator_fault else ""]
            if pose_fault is not None and actuator_fault is not None and pose_fault.cause == actuator_fault.cause:
                causes = [f"{self.pose_source.name} and {self.actuator.name}: {pose_fault.cause}"]  # one link
            takeover = actuator_fault is not None and actuator_fault.takeover
            return Ending("; ".join(c for c in causes if c), "takeover" if takeover else "failsafe")
        if sample is None:
            return Ending(f"no pose from {self.pose_source.name}", "failsafe")
        age_s = now - sample.measured_monotonic_s
        if age_s > self.config.failsafe.pose_stale_s:
            return Ending(f"pose stale: newest from {self.pose_source.name} is {age_s:.3f} s old "
                          f"(limit {self.config.failsafe.pose_stale_s} s)", "failsafe")
        not_following = self.wheels_not_following(now)
        if not_following is not None:
            return Ending(not_following, "failsafe")
        failed = self.telemetry.failed
        if failed is not None and self.config.recorder.stop_on_error:
            return Ending(f"recorder failed: {failed}", "failsafe")
        return None

    def pose_held(self, now: float, sample: PoseSample) -> bool:
        """The pose is older than ``pose_hold_s`` (but not yet stale): no command may be
        computed from it; the loop ramps toward zero until a new one comes."""
        return now - sample.measured_monotonic_s > self.config.failsafe.pose_hold_s

    def wheels_not_following(self, now: float) -> str | None:
        """Why a wheel is not following its command (off by more than the tolerance for longer than the
        configured time), or None."""
        feedback = self.actuator.feedback()
        if feedback is None:
            return None
        R = self.config.rover.wheel_radius_m
        command = self.last_command()
        commanded = wheel_speeds_from_twist(command.v_mps, command.w_radps, R, self.config.rover.track_width_m)
        speeds = feedback.speeds
        # The wheel further off its command (the left one on a tie).
        if abs(commanded.right_radps - speeds.right_radps) > abs(commanded.left_radps - speeds.left_radps):
            worst_side, worst_cmd, worst_meas = "right", commanded.right_radps, speeds.right_radps
        else:
            worst_side, worst_cmd, worst_meas = "left", commanded.left_radps, speeds.left_radps
        if abs(worst_cmd - worst_meas) * R <= self.config.failsafe.wheel_follow_tolerance_mps:
            self._wheel_off_since = None
            return None
        if self._wheel_off_since is None:
            self._wheel_off_since = now
            return None
        if now - self._wheel_off_since < self.config.failsafe.wheel_follow_time_s:
            return None
        return (f"{worst_side} wheel not following its command: commanded {worst_cmd * R:.2f} m/s, measured "
                f"{worst_meas * R:.2f} m/s for {now - self._wheel_off_since:.2f} s")


#: Less than this far and this much turned since the last progress is no progress.
NO_PROGRESS_DISTANCE_M = 0.05
NO_PROGRESS_TURN_RAD = math.radians(5.0)


class ProgressWatch:
    """Tracking that makes no progress: the path unfinished, the rover moved less than
    :data:`NO_PROGRESS_DISTANCE_M` and turned less than :data:`NO_PROGRESS_TURN_RAD` for
    ``no_progress_s`` of its measurements (the time is the poses' own: a pose that stops coming
    is the stale-pose failsafe's, never taken for a rover that stands still). A car facing too
    far from its path stalls this way: its desired point waits for it, so every term of
    (27)-(28) goes to zero with ``v_r``, and it cannot turn on the spot toward the path as a
    skid-steer rover does."""

    def __init__(self, no_progress_s: float | None, min_turn_radius_m: float) -> None:
        self.no_progress_s = no_progress_s
        self.min_turn_radius_m = min_turn_radius_m
        self._since: tuple[float, Pose2D] | None = None

    def reset(self) -> None:
        self._since = None

    def check(self, step: TrackerStep) -> Ending | None:
        """After a tracker step: an Ending once its poses have shown no progress for too long."""
        if self.no_progress_s is None or step.finished:
            self._since = None
            return None
        pose, measured_s = step.pose, step.pose_measured_monotonic_s
        if self._since is None:
            self._since = (measured_s, pose)
            return None
        since_s, anchor = self._since
        moved_m = math.hypot(pose.x_m - anchor.x_m, pose.y_m - anchor.y_m)
        turned_rad = abs(wrap_angle_rad(pose.theta_rad - anchor.theta_rad))
        if moved_m >= NO_PROGRESS_DISTANCE_M or turned_rad >= NO_PROGRESS_TURN_RAD:
            self._since = (measured_s, pose)
            return None
        if measured_s - since_s < self.no_progress_s:
            return None
        cause = (f"no progress: the rover moved {moved_m:.2f} m and turned {math.degrees(turned_rad):.0f} deg in "
                 f"{measured_s - since_s:.1f} s with the path unfinished, {step.e_L_m:+.2f} m beside and "
                 f"{math.degrees(step.e_theta_rad):+.0f} deg off the point it tracks")
        if self.min_turn_radius_m > 0.0:
            cause += (f" (a rover with rover.min_turn_radius_m {self.min_turn_radius_m:g} m cannot turn on the spot "
                      "toward its path: start it facing along the path, or drive it onto the path)")
        return Ending(cause, "failsafe")
