"""Wheel odometry from both axes' encoder estimates: the rover's :class:`~drivers.interfaces.PoseSource`."""

from __future__ import annotations

import logging
import math

from drivers.interfaces import Fault, PoseSource
from drivers.odrive.link import OdriveCanLink, RateLimitedLog
from drivers.odrive.protocol import SIDES
from service.tracking.kinematics import integrate_arc, twist_from_wheel_speeds
from service.tracking.types import Pose2D, PoseSample, Twist2D, WheelSpeeds

logger = logging.getLogger(__name__)


class _WheelTrack:
    pos_rad: float | None = None
    vel_radps: float = 0.0
    t_s: float = 0.0
    used_pos_rad: float = 0.0
    fresh: bool = False
    reject_streak: int = 0


class WheelOdometry(PoseSource):
    """Pose from the encoder estimates of both wheels.

    Each time both wheels have a new estimate, the position deltas give the
    distance and heading change by the inverse of (25)-(26) in NED (a faster
    left wheel turns the rover with positive ``w``, to its right), and the pose
    moves by exact arc integration. The sample is stamped with the newer
    frame's receive time; the twist comes from the velocity estimates.

    A position step larger than ``max_wheel_speed_radps`` allows in the time
    between two frames (plus ``jump_tolerance_rad``) is counted and ignored.
    The time between two frames is taken as at least ``min_jump_interval_s``:
    adapters that deliver frames in batches (USB, serial) stamp them closer
    together than they were measured.

    The pose is never silently re-based. After ``rebaseline_after`` such steps
    in a row (an encoder that restarted from another count, e.g. a rebooted
    axis), or a gap of more than ``max_estimate_gap_s`` without estimates from a
    wheel (an outage of the bus: what the wheel did meanwhile is unknown), the
    pose is declared *lost*: :meth:`fault` says why from then on, the pose stops
    moving, and the daemon stops. There is no re-localisation: a new run starts
    from the configured initial pose.
    """

    name = "wheel_odometry"

    def __init__(
        self,
        link: OdriveCanLink,
        *,
        wheel_radius_m: float,
        track_width_m: float,
        initial_pose: Pose2D,
        max_wheel_speed_radps: float = 100.0,
        jump_tolerance_rad: float = 0.05,
        min_jump_interval_s: float = 0.05,
        max_estimate_gap_s: float = 0.5,
        rebaseline_after: int = 3,
    ) -> None:
        for label, value in (("wheel_radius_m", wheel_radius_m), ("track_width_m", track_width_m),
                             ("max_wheel_speed_radps", max_wheel_speed_radps)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"WheelOdometry.{label} must be > 0, got {value!r}")
        self._link = link
        self._R_m = wheel_radius_m
        self._D_w_m = track_width_m
        self._initial_pose = initial_pose
        self._max_wheel_speed_radps = max_wheel_speed_radps
        self._jump_tolerance_rad = jump_tolerance_rad
        self._min_jump_interval_s = min_jump_interval_s
        self._max_estimate_gap_s = max_estimate_gap_s
        self._rebaseline_after = rebaseline_after
        self._tracks: dict[str, _WheelTrack] = {side: _WheelTrack() for side in SIDES}
        self._pose: Pose2D | None = None
        self._sample: PoseSample | None = None
        self._log = RateLimitedLog()
        #: Why the pose is lost, once it is (latched for the rest of the run).
        self._lost: str | None = None
        link.add_estimate_listener(self._on_estimate)

    def describe(self) -> str:
        return f"wheel odometry from the ODrive encoder estimates on CAN {self._link.channel}"

    def fault(self) -> Fault | None:
        return None if self._lost is None else Fault(self._lost)

    def _lose(self, cause: str) -> None:
        if self._lost is None:
            self._lost = f"pose lost: {cause}; odometry does not re-base on its own"
            self._link.count_event("odometry_lost")
            logger.error("odometry: %s", self._lost)

    def latest(self) -> PoseSample | None:
        return self._sample

    def _on_estimate(self, side: str, pos_rad: float, vel_radps: float, t_s: float) -> None:
        track = self._tracks[side]
        if not (math.isfinite(pos_rad) and math.isfinite(vel_radps)):
            self._link.count_event("nonfinite")
            return
        if self._lost is not None:
            return
        if track.pos_rad is not None and t_s - track.t_s > self._max_estimate_gap_s:
            self._lose(f"no {side} wheel estimate for {t_s - track.t_s:.2f} s (limit {self._max_estimate_gap_s:.2f} s)"
                       f", then its position moved {pos_rad - track.pos_rad:.3f} rad: what the wheel did in the gap "
                       "is unknown")
            return
        if track.pos_rad is not None:
            dt_s = max(self._min_jump_interval_s, t_s - track.t_s)
            allowed_rad = 1.5 * self._max_wheel_speed_radps * dt_s + self._jump_tolerance_rad
            step_rad = pos_rad - track.pos_rad
            if abs(step_rad) > allowed_rad:
                track.reject_streak += 1
                self._link.count_event("odometry_jumps")
                if track.reject_streak < self._rebaseline_after:
                    self._log.log(f"jump-{side}", logging.WARNING,
                                  "odometry: %s wheel jumped %.3f rad in %.4f s (at most %.3f possible); ignored",
                                  side, step_rad, dt_s, allowed_rad)
                    return
                self._lose(f"{side} wheel position jumped {step_rad:.3f} rad for {track.reject_streak} frames in "
                           "a row (a rebooted axis restarts its count)")
                return
        track.reject_streak = 0
        track.pos_rad = pos_rad
        track.vel_radps = vel_radps
        track.t_s = t_s
        track.fresh = True
        tracks = self._tracks
        if tracks["left"].fresh and tracks["right"].fresh:
            self._integrate()

    def _integrate(self) -> None:
        left, right = self._tracks["left"], self._tracks["right"]
        assert left.pos_rad is not None and right.pos_rad is not None
        if self._pose is None:
            self._pose = self._initial_pose
        else:
            ds_left_m = self._R_m * (left.pos_rad - left.used_pos_rad)
            ds_right_m = self._R_m * (right.pos_rad - right.used_pos_rad)
            distance_m = 0.5 * (ds_left_m + ds_right_m)
            # NED: a left wheel running ahead turns the rover clockwise (positive theta).
            dtheta_rad = (ds_left_m - ds_right_m) / self._D_w_m
            # The arc depends only on distance and heading change: integrate over a unit "time".
            self._pose = integrate_arc(self._pose, distance_m, dtheta_rad, 1.0)
        left.used_pos_rad = left.pos_rad
        right.used_pos_rad = right.pos_rad
        left.fresh = right.fresh = False
        twist: Twist2D = twist_from_wheel_speeds(WheelSpeeds(left.vel_radps, right.vel_radps), self._R_m, self._D_w_m)
        self._sample = PoseSample(
            pose=self._pose,
            twist=twist,
            measured_monotonic_s=max(left.t_s, right.t_s),
            source=self.name,
        )
        self._announce_sample()
