"""The tracker's path figures and its baselines, one step at a time with answers by hand."""

from __future__ import annotations

import math

import pytest

from service.tracking.baselines import RegulatedPurePursuit, RppParams, Stanley, StanleyParams
from service.tracking.control import BacksteppingController, BacksteppingGains
from service.tracking.limits import RoverLimits
from service.tracking.paths import Line, TimeWarp, Trajectory, WaypointPath
from service.tracking.tracker import Tracker
from service.tracking.types import Pose2D

ELL = [(0.0, 0.0), (2.0, 0.0), (2.0, 2.0)]


def test_a_waypoint_path_gives_the_cross_track_and_the_corner_outside() -> None:
    tracker = Tracker(WaypointPath(ELL, 0.5, 0.5, 0.5), BacksteppingController(BacksteppingGains(1.0, 1.0, 1.0)),
                      RoverLimits())
    # Far from the corner (s = 0.2, 1.8 m before it), 0.1 m to the right: no corner figure.
    step = tracker.step(0.0, Pose2D(0.2, 0.1, 0.0), 0.0)
    assert step.path_cross_track_m == pytest.approx(0.1)
    assert step.corner_outside_m is None
    # Straight past the corner, 0.3 m beyond the vertex: outside the right turn, on its left.
    step = tracker.step(0.1, Pose2D(2.3, 0.0, 0.0), 0.1)
    assert step.path_cross_track_m == pytest.approx(-0.3)
    assert step.corner_outside_m == pytest.approx(0.3)
    # On the inside of the corner: zero outside.
    step = tracker.step(0.2, Pose2D(1.9, 0.1, 0.0), 0.2)
    assert step.corner_outside_m == 0.0
    assert step.path_cross_track_m == pytest.approx(0.1)


def test_an_endless_trajectory_has_no_path_figures() -> None:
    reference = Trajectory(Line(0.0, 0.0, 0.0, 1.0), TimeWarp(tau_s=0.0, tau2_s=0.0, duration_s=None))
    tracker = Tracker(reference, BacksteppingController(BacksteppingGains(1.0, 1.0, 1.0)), RoverLimits())
    assert tracker.path is None
    step = tracker.step(0.0, Pose2D(0.0, 0.4, 0.0), 0.0)
    assert step.path_cross_track_m is None and step.corner_outside_m is None


def test_a_baseline_needs_a_path() -> None:
    reference = Trajectory(Line(0.0, 0.0, 0.0, 1.0), TimeWarp(tau_s=0.0, tau2_s=0.0, duration_s=None))
    with pytest.raises(ValueError, match="pure_pursuit follows a path"):
        Tracker(reference, RegulatedPurePursuit(RppParams()), RoverLimits())


def test_a_baseline_follows_the_path_at_the_references_cruise_speed() -> None:
    # Stanley on the path, on its first leg, heading along it: v = the cruise speed 0.7 (Kp = 1),
    # no turn; the tracker's command is the follower's (no limit acts).
    stanley = Stanley(StanleyParams())
    tracker = Tracker(WaypointPath(ELL, 0.7, 0.5, 0.5), stanley, RoverLimits())
    assert stanley.speed_mps == 0.7
    step = tracker.step(0.0, Pose2D(0.2, 0.0, 0.0), 0.0)
    assert (step.v_c_mps, step.w_c_radps) == (pytest.approx(0.7), pytest.approx(0.0, abs=1e-12))
    assert step.controller == "stanley"
    # The next step starts from the last command: with Kp = 0.5 the speed goes half way.
    slow = Stanley(StanleyParams(Kp=0.5))
    tracker = Tracker(WaypointPath(ELL, 0.7, 0.5, 0.5), slow, RoverLimits())
    first = tracker.step(0.0, Pose2D(0.2, 0.0, 0.0), 0.0)
    assert first.v_c_mps == pytest.approx(0.35)
    second = tracker.step(0.1, Pose2D(0.2, 0.0, 0.0), 0.1)
    assert second.v_c_mps == pytest.approx(0.35 + 0.5 * 0.35)
    # A speed of its own is kept.
    own = Stanley(StanleyParams(target_speed_mps=0.3))
    Tracker(WaypointPath(ELL, 0.7, 0.5, 0.5), own, RoverLimits())
    assert own.speed_mps == 0.3
    assert math.isfinite(second.w_c_radps)
