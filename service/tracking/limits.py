"""The rover's limits on a velocity command, applied after any controller.

They belong to the rover, not to the controller: a maximum forward speed,
a maximum turn rate, a wheel speed limit, and linear and angular acceleration
limits. Speed limits scale ``v`` and ``w`` together, so the commanded
curvature ``w / v`` is kept and the path does not bend under saturation. The
acceleration limit moves the command from the previous one toward the
saturated target along a straight line in the ``(v, w)`` plane, as far as both
acceleration limits allow; every point of that line is inside the (convex)
speed limits, so the result is too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from service.tracking.types import Twist2D, require_finite


@dataclass(frozen=True, slots=True)
class RoverLimits:
    #: Largest forward speed either way; inf for none.
    max_speed_mps: float = math.inf
    #: Largest turn rate either way; inf for none.
    max_turn_rate_radps: float = math.inf
    #: Largest wheel angular velocity either way; inf for none.
    max_wheel_speed_radps: float = math.inf
    #: Largest change of forward speed per second; inf for none.
    max_accel_mps2: float = math.inf
    #: Largest change of turn rate per second; inf for none.
    max_ang_accel_radps2: float = math.inf
    #: Needed to turn (v, w) into wheel speeds (25)-(26).
    wheel_radius_m: float = 0.1
    track_width_m: float = 0.5
    #: The tightest turn the rover can make (a car's steering limit): ``|w| <= |v| / radius``;
    #: 0 for none (a differential drive turns on the spot).
    min_turn_radius_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("max_speed_mps", "max_turn_rate_radps", "max_wheel_speed_radps", "max_accel_mps2",
                     "max_ang_accel_radps2", "wheel_radius_m", "track_width_m"):
            value = getattr(self, name)
            if math.isnan(value) or value <= 0.0:
                raise ValueError(f"RoverLimits.{name} must be > 0, got {value!r}")
        if not (math.isfinite(self.min_turn_radius_m) and self.min_turn_radius_m >= 0.0):
            raise ValueError(f"RoverLimits.min_turn_radius_m must be >= 0 and finite, got {self.min_turn_radius_m!r}")


@dataclass(slots=True)
class LimitedCommand:
    twist: Twist2D
    #: The names of the limits that acted, in the order applied.
    limited_by: tuple[str, ...]


def saturate_speed(v_mps: float, w_radps: float, limits: RoverLimits) -> tuple[float, float, tuple[str, ...]]:
    """Scale ``(v, w)`` by one factor so that the speed, turn-rate and wheel-speed
    limits all hold; the curvature is kept. First, on a rover with a minimum turning radius,
    ``w`` is cut to ``|v| / radius`` (the one limit that changes the curvature: it is the curvature's)."""
    acted: list[str] = []
    if limits.min_turn_radius_m > 0.0 and abs(w_radps) * limits.min_turn_radius_m > abs(v_mps):
        w_radps = math.copysign(abs(v_mps) / limits.min_turn_radius_m, w_radps)
        acted.append("min_turn_radius")
    scale = 1.0
    if abs(v_mps) > limits.max_speed_mps:
        scale = min(scale, limits.max_speed_mps / abs(v_mps))
        acted.append("max_speed")
    if abs(w_radps) > limits.max_turn_rate_radps:
        scale = min(scale, limits.max_turn_rate_radps / abs(w_radps))
        acted.append("max_turn_rate")
    # (25)-(26): the faster wheel turns at (|v| + D_w |w| / 2) / R.
    fastest_wheel_radps = (abs(v_mps) + 0.5 * limits.track_width_m * abs(w_radps)) / limits.wheel_radius_m
    if fastest_wheel_radps > limits.max_wheel_speed_radps:
        scale = min(scale, limits.max_wheel_speed_radps / fastest_wheel_radps)
        acted.append("max_wheel_speed")
    return v_mps * scale, w_radps * scale, tuple(acted)


def limit_acceleration(target: Twist2D, previous: Twist2D, dt_s: float,
                       limits: RoverLimits) -> tuple[Twist2D, bool]:
    """Move from ``previous`` toward ``target`` no faster than the acceleration
    limits allow over ``dt_s``; one factor for both, so the change keeps its direction."""
    dv = target.v_mps - previous.v_mps
    dw = target.w_radps - previous.w_radps
    fraction = 1.0
    if abs(dv) > limits.max_accel_mps2 * dt_s:
        fraction = min(fraction, limits.max_accel_mps2 * dt_s / abs(dv))
    if abs(dw) > limits.max_ang_accel_radps2 * dt_s:
        fraction = min(fraction, limits.max_ang_accel_radps2 * dt_s / abs(dw))
    if fraction >= 1.0:
        return target, False
    return Twist2D(previous.v_mps + fraction * dv, previous.w_radps + fraction * dw), True


def apply_limits(v_c: float, w_c: float, previous: Twist2D, dt_s: float, limits: RoverLimits) -> LimitedCommand:
    """Saturate the controller's command, then limit its acceleration from the
    previous command sent. Non-finite input raises; it never becomes a command."""
    if not math.isfinite(v_c + w_c + dt_s + previous.v_mps + previous.w_radps):  # (inlined: runs every step)
        require_finite("apply_limits", "v_c w_c dt_s previous_v previous_w",
                       v_c, w_c, dt_s, previous.v_mps, previous.w_radps)
    if dt_s < 0.0:
        raise ValueError(f"apply_limits: dt_s must be >= 0, got {dt_s}")
    v_sat, w_sat, acted = saturate_speed(v_c, w_c, limits)
    limited, accel_acted = limit_acceleration(Twist2D(v_sat, w_sat), previous, dt_s, limits)
    if accel_acted:
        acted = (*acted, "max_accel")
    return LimitedCommand(limited, acted)


def ramp_down(previous: Twist2D, dt_s: float, limits: RoverLimits) -> Twist2D:
    """One step of a smooth stop: toward zero within the acceleration limits."""
    return limit_acceleration(Twist2D(0.0, 0.0), previous, dt_s, limits)[0]
