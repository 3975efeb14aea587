"""The records the tracker and the runtime produce, as the recorder stores them.

One :class:`TrackerStep` per control step, from the lock-step scenario runner
and from the daemon alike, so a simulated run and a field run are reviewed
the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

from service.tracking.types import Pose2D, WheelSpeeds


@dataclass(slots=True)
class TrackerStep:
    """Everything one control step computed, in the paper's symbols."""

    #: Time since tracking started (monotonic clock), and the measured step.
    t_s: float
    dt_s: float
    #: The measured pose used by this step, and the monotonic time it was measured.
    pose: Pose2D
    pose_measured_monotonic_s: float
    #: The desired posture P_d (5) and the desired velocities (6)-(7) or the ramps of V.
    desired: Pose2D
    v_d_mps: float
    w_d_radps: float
    #: The local error E_p (3).
    e_D_m: float
    e_L_m: float
    e_theta_rad: float
    #: Neuron states: v_s of (16)/(29); beta of (30) (None for controllers without it).
    v_s_mps: float | None
    beta_rad: float | None
    #: The controller's output before the rover's limits.
    v_c_raw_mps: float
    w_c_raw_radps: float
    #: The command after the limits, sent to the rover.
    v_c_mps: float
    w_c_radps: float
    #: Which limits acted this step (empty when none did).
    limited_by: tuple[str, ...]
    #: The wheel speeds (25)-(26) of the limited command.
    wheels: WheelSpeeds
    #: The reference has reached its end.
    finished: bool
    controller: str
    #: The signed distance of the pose to the path itself (the polyline or the curve, not the
    #: moving desired point), positive to the right; None where the reference has no path.
    path_cross_track_m: float | None = None
    #: How far outside the turn the pose is while its closest point is near a corner (0 inside
    #: it); None away from corners.
    corner_outside_m: float | None = None
