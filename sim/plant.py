"""The simulated rover: a differential drive whose wheels are first-order motors.

Each wheel follows its commanded angular velocity through a first-order lag
(time constant ``motor_time_constant_s``), limited in speed and acceleration.
The ground moves by the wheel speed less a random slip; the encoders measure
the wheel's own rotation (so slip shows up as odometry drift, as on a real
rover), quantised to the encoder's counts and with Gaussian noise. All
randomness comes from one seeded generator, so runs repeat.

With every option at its default the plant is *ideal*: the wheels take the
commanded speed at once and the pose moves exactly as the unicycle (2), as in
the paper's simulations.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

from service.tracking.kinematics import integrate_arc, twist_from_wheel_speeds
from service.tracking.types import Pose2D, Twist2D, WheelSpeeds, require_finite


@dataclass(frozen=True, slots=True)
class PlantParams:
    wheel_radius_m: float = 0.1
    track_width_m: float = 0.5
    #: First-order motor lag; 0 means the wheel takes its command at once.
    motor_time_constant_s: float = 0.0
    #: Wheel speed limit of the motor; inf means none.
    max_wheel_speed_radps: float = math.inf
    #: Wheel acceleration limit of the motor; inf means none.
    max_wheel_accel_radps2: float = math.inf
    #: Mean fraction of wheel speed lost to slip on the ground (0..1).
    slip_fraction: float = 0.0
    #: Standard deviation of the per-step slip fraction, drawn for each wheel
    #: on its own (so slip also adds heading noise).
    slip_std: float = 0.0
    #: Encoder counts per wheel revolution; 0 means an exact encoder.
    encoder_counts_per_rev: int = 0
    #: Standard deviation of the encoder position noise, radians of wheel.
    encoder_noise_rad: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        checks = {
            "wheel_radius_m": self.wheel_radius_m > 0.0,
            "track_width_m": self.track_width_m > 0.0,
            "motor_time_constant_s": self.motor_time_constant_s >= 0.0,
            "max_wheel_speed_radps": self.max_wheel_speed_radps > 0.0,
            "max_wheel_accel_radps2": self.max_wheel_accel_radps2 > 0.0,
            "slip_fraction": 0.0 <= self.slip_fraction < 1.0,
            "slip_std": self.slip_std >= 0.0,
            "encoder_counts_per_rev": self.encoder_counts_per_rev >= 0,
            "encoder_noise_rad": self.encoder_noise_rad >= 0.0,
        }
        bad = [f"{name}={getattr(self, name)!r}" for name, ok in checks.items() if not ok]
        if bad:
            raise ValueError(f"plant parameters out of range: {', '.join(bad)}")

    @property
    def ideal(self) -> bool:
        return (
            self.motor_time_constant_s == 0.0
            and math.isinf(self.max_wheel_speed_radps)
            and math.isinf(self.max_wheel_accel_radps2)
            and self.slip_fraction == 0.0
            and self.slip_std == 0.0
        )


class DiffDrivePlant:
    """The true state of the simulated rover, stepped by whoever owns the clock."""

    def __init__(self, params: PlantParams, initial_pose: Pose2D) -> None:
        self.params = params
        self.pose = initial_pose
        self.wheel_speeds = WheelSpeeds(0.0, 0.0)
        self.wheel_positions_rad = (0.0, 0.0)
        self.command = WheelSpeeds(0.0, 0.0)
        #: Fault injection: a stalled wheel does not turn whatever it is told.
        self.stalled_left = False
        self.stalled_right = False
        # Separate generators, so how often the encoders are read does not
        # change the ground truth of a seeded run.
        self._ideal = params.ideal
        self._slip_rng = random.Random(params.seed)
        self._encoder_rng = random.Random(params.seed + 1_000_003)

    def set_command(self, command: WheelSpeeds) -> None:
        if not math.isfinite(command.left_radps + command.right_radps):  # (the check inlined: every step)
            require_finite("plant command", "left_radps right_radps", command.left_radps, command.right_radps)
        self.command = command

    @property
    def ground_twist(self) -> Twist2D:
        """The body twist the wheels would give without slip."""
        p = self.params
        return twist_from_wheel_speeds(self.wheel_speeds, p.wheel_radius_m, p.track_width_m)

    def _next_wheel_speed(self, current: float, command: float, stalled: bool, dt_s: float) -> float:
        p = self.params
        if stalled:
            return 0.0
        command = max(-p.max_wheel_speed_radps, min(p.max_wheel_speed_radps, command))
        if p.motor_time_constant_s > 0.0:
            target = current + (command - current) * (1.0 - math.exp(-dt_s / p.motor_time_constant_s))
        else:
            target = command
        max_change = p.max_wheel_accel_radps2 * dt_s
        return current + max(-max_change, min(max_change, target - current))

    def _slip(self) -> float:
        p = self.params
        if p.slip_std > 0.0:
            return min(1.0, max(0.0, self._slip_rng.gauss(p.slip_fraction, p.slip_std)))
        return p.slip_fraction

    def step(self, dt_s: float) -> None:
        """Advance the true state by ``dt_s`` seconds with the held command."""
        if not dt_s > 0.0:
            raise ValueError(f"plant step: dt_s must be > 0, got {dt_s!r}")
        if self._ideal and not (self.stalled_left or self.stalled_right):
            # The paper's plant: the wheels take the command at once, no slip.
            command = self.command
            left_pos, right_pos = self.wheel_positions_rad
            self.wheel_positions_rad = (left_pos + command.left_radps * dt_s, right_pos + command.right_radps * dt_s)
            self.wheel_speeds = command
            twist = twist_from_wheel_speeds(command, self.params.wheel_radius_m, self.params.track_width_m)
            self.pose = integrate_arc(self.pose, twist.v_mps, twist.w_radps, dt_s)
            return
        before = self.wheel_speeds
        after = WheelSpeeds(
            self._next_wheel_speed(before.left_radps, self.command.left_radps, self.stalled_left, dt_s),
            self._next_wheel_speed(before.right_radps, self.command.right_radps, self.stalled_right, dt_s),
        )
        if self.params.motor_time_constant_s == 0.0 and math.isinf(self.params.max_wheel_accel_radps2):
            # The wheel takes its command at the start of the step and holds it.
            mean_left, mean_right = after.left_radps, after.right_radps
        else:
            # The speed moves over the step; take it as linear (trapezoid).
            mean_left = 0.5 * (before.left_radps + after.left_radps)
            mean_right = 0.5 * (before.right_radps + after.right_radps)
        left_pos, right_pos = self.wheel_positions_rad
        self.wheel_positions_rad = (left_pos + mean_left * dt_s, right_pos + mean_right * dt_s)
        self.wheel_speeds = after
        ground = WheelSpeeds(mean_left * (1.0 - self._slip()), mean_right * (1.0 - self._slip()))
        twist = twist_from_wheel_speeds(ground, self.params.wheel_radius_m, self.params.track_width_m)
        self.pose = integrate_arc(self.pose, twist.v_mps, twist.w_radps, dt_s)

    def measured_wheel_positions_rad(self) -> tuple[float, float]:
        """What the encoders read: quantised to counts, with noise."""
        return (self._measure(self.wheel_positions_rad[0]), self._measure(self.wheel_positions_rad[1]))

    def _measure(self, position_rad: float) -> float:
        p = self.params
        if p.encoder_noise_rad > 0.0:
            position_rad += self._encoder_rng.gauss(0.0, p.encoder_noise_rad)
        if p.encoder_counts_per_rev > 0:
            rad_per_count = 2.0 * math.pi / p.encoder_counts_per_rev
            position_rad = round(position_rad / rad_per_count) * rad_per_count
        return position_rad
