"""The no-progress failsafe on its own: a rover that neither moves 5 cm nor turns 5 degrees for
``no_progress_s`` while its path is unfinished."""

from __future__ import annotations

import dataclasses
import math

import pytest

from service.failsafes import ProgressWatch
from service.scenarios import shipped_scenario
from service.tracking.telemetry import TrackerStep
from service.tracking.types import Pose2D
from sim.scenario import run_scenario


@pytest.fixture(scope="module")
def template() -> TrackerStep:
    return run_scenario(shipped_scenario("paper-straight")).steps[5]


def at(step: TrackerStep, t_s: float, x_m: float, theta_rad: float = 0.0, finished: bool = False) -> TrackerStep:
    """The step with a pose measured at ``t_s``."""
    return dataclasses.replace(step, pose=Pose2D(x_m, 0.0, theta_rad), pose_measured_monotonic_s=t_s,
                               finished=finished)


def test_creeping_under_5_cm_for_the_time_allowed_ends_it_naming_it(template: TrackerStep) -> None:
    watch = ProgressWatch(3.0, 0.0)
    endings = [watch.check(at(template, 0.1 * k, 0.001 * k)) for k in range(31)]  # 3 cm in 3 s
    assert all(e is None for e in endings[:-1])
    last = endings[-1]
    assert last is not None and last.kind == "failsafe"
    assert last.cause.startswith("no progress: the rover moved 0.03 m and turned 0 deg in 3.0 s")
    assert "min_turn_radius_m" not in last.cause


def test_moving_5_cm_or_turning_5_degrees_is_progress(template: TrackerStep) -> None:
    for step_of in (lambda k: at(template, 0.1 * k, 0.0051 * k),
                    lambda k: at(template, 0.1 * k, 0.0, math.radians(0.51) * k)):
        watch = ProgressWatch(3.0, 0.0)
        assert all(watch.check(step_of(k)) is None for k in range(200))


def test_a_finished_path_or_none_never_ends_it(template: TrackerStep) -> None:
    finished = ProgressWatch(3.0, 0.0)
    assert all(finished.check(at(template, 0.1 * k, 0.0, finished=True)) is None for k in range(100))
    off = ProgressWatch(None, 0.0)
    assert all(off.check(at(template, 0.1 * k, 0.0)) is None for k in range(100))


def test_a_car_is_told_why(template: TrackerStep) -> None:
    watch = ProgressWatch(1.0, 0.9)
    endings = [watch.check(at(template, 0.1 * k, 0.0)) for k in range(11)]
    assert endings[-1] is not None and "rover.min_turn_radius_m 0.9 m cannot turn on the spot" in endings[-1].cause


def test_reset_starts_the_time_again(template: TrackerStep) -> None:
    watch = ProgressWatch(1.0, 0.0)
    assert all(watch.check(at(template, 0.1 * k, 0.0)) is None for k in range(10))
    watch.reset()
    assert all(watch.check(at(template, 1.0 + 0.1 * k, 0.0)) is None for k in range(10))
    assert watch.check(at(template, 2.0, 0.0)) is not None


def test_a_pose_that_stops_coming_is_not_taken_for_a_rover_that_stands_still(template: TrackerStep) -> None:
    """Steps on one frozen pose (its source died): no time passes for the watch; the stale-pose
    failsafe ends that run, naming the real cause."""
    watch = ProgressWatch(1.0, 0.0)
    assert all(watch.check(at(template, 5.0, 0.0)) is None for _ in range(1000))
