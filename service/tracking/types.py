"""Value types shared by the control math, the drivers and the simulator.

Plain records with SI units in every name where the unit is not obvious.
Treat them as immutable. The ones made on every control step are not
``frozen`` dataclasses only because a frozen dataclass costs three times as
much to construct, on the 100 Hz hot path.
The one local frame is MAVLink's local NED: x north, y east, heading ``theta``
from north, positive clockwise seen from above. The unicycle equations (2)
hold unchanged in it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


class NonFiniteInputError(ValueError):
    """A NaN or infinite number reached the control math (a bad pose, a bad gain)."""


def require_finite(where: str, names: str, *values: float) -> None:
    """Raise :class:`NonFiniteInputError` if any value is NaN or infinite.

    ``names`` are the values' names, space-separated, for the message. Cheap
    when all is well (one C-level sum), since it guards the 100 Hz hot path.
    """
    if math.isfinite(sum(values)):
        return
    bad = [f"{name}={value!r}" for name, value in zip(names.split(), values, strict=True)
           if not math.isfinite(value)]
    if bad:  # (a sum of finite values can overflow: that alone is no error)
        raise NonFiniteInputError(f"{where}: non-finite input {', '.join(bad)}")


def wrap_angle_rad(angle_rad: float) -> float:
    """Wrap an angle into [-pi, pi) (an angle within an ulp below -pi rounds to +pi: the same heading)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(slots=True)
class Pose2D:
    """A posture ``P = [x, y, theta]`` of (2)-(3)."""

    x_m: float
    y_m: float
    theta_rad: float


@dataclass(slots=True)
class Twist2D:
    """Forward and angular velocity ``[v, w]`` of the unicycle (2)."""

    v_mps: float
    w_radps: float


@dataclass(frozen=True, slots=True)
class PoseSample:
    """A measured pose with the monotonic time it was measured at.

    ``source`` names the driver that produced it, for logs.
    """

    pose: Pose2D
    twist: Twist2D
    measured_monotonic_s: float
    source: str = ""


@dataclass(slots=True)
class WheelSpeeds:
    """Wheel angular velocities of (25)-(26), positive driving the rover forward."""

    left_radps: float
    right_radps: float


@dataclass(frozen=True, slots=True)
class WheelFeedback:
    """Measured wheel speeds (and positions, when the driver has them)."""

    speeds: WheelSpeeds
    left_pos_rad: float | None
    right_pos_rad: float | None
    measured_monotonic_s: float


@dataclass(frozen=True, slots=True)
class DriveCommand:
    """What the actuator is told each control cycle.

    The body twist and the wheel speeds are the same command in two forms;
    a wheel-level actuator uses ``wheels``, an autopilot uses ``twist``.
    """

    twist: Twist2D
    wheels: WheelSpeeds
