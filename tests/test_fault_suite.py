"""The fault suite: the whole daemon, in-process, against the simulated ODrive rover on
python-can's virtual bus, recording to a real MCAP file, with one fault per case. Every case
is judged by the same invariants:

- no command is non-finite or beyond the rover's speed, turn-rate or wheel-speed limits;
- every command follows the previous one within the acceleration limits, and the last is zero
  (every way out decelerates within the limits);
- the summary is complete: printed, returned, and recorded on ``/summary`` in the MCAP log, which
  also holds the state transitions to ``idle`` and, for a fault, the ``/failsafe`` event;
- the cause is named, in the summary and in the log.

Faults come from the simulator (``--fault``), from the config, or are injected into a real part
of the daemon by wrapping one of its methods to raise or to freeze after a number of calls: the
parts themselves are the real ones (no part is replaced by a mock).
"""

from __future__ import annotations

import errno
import itertools
import json
import math
import os
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import pytest
from can.interfaces.virtual import VirtualBus
from mcap.reader import make_reader

from drivers.odrive import OdriveCanLink, WheelOdometry
from service.config import DaemonConfig
from service.recording.recorder import Recorder
from service.runtime import EXIT_FAILSAFE, EXIT_INTERNAL, EXIT_OK
from service.tracking.control import DiscretePathController
from service.tracking.paths import ExpressionError, PlannedWaypointPath, WaypointPath
from tests.daemon_harness import Observer, assert_commands_within_acceleration_limits, merge, run, straight_config

Patch = Callable[[pytest.MonkeyPatch], None]


@dataclass(frozen=True)
class Case:
    name: str
    cause: str  # a substring the named cause must hold ("a|b": either)
    exit_code: int
    faults: tuple[str, ...] = ()
    config: dict[str, Any] = field(default_factory=dict)
    patch: Patch | None = None
    #: After the fault, the commands' size must never grow (a frozen or stale pose).
    never_grow_after_freeze: bool = False
    #: The fault breaks the recording of the commands themselves (they are checked on the observer).
    log_commands_complete: bool = True


#: Tracker steps seen so far in this run (counted on the observer): faults are injected at a step.
_steps = {"count": 0}


def _count_steps(monkeypatch: pytest.MonkeyPatch) -> None:
    _steps["count"] = 0
    original = Observer.write_step

    def write_step(self: Observer, step: Any) -> None:
        original(self, step)
        _steps["count"] += 1

    monkeypatch.setattr(Observer, "write_step", write_step)


def _from_step(monkeypatch: pytest.MonkeyPatch, owner: Any, name: str, step: int,
               fail: Callable[..., Any], when: Callable[[tuple[Any, ...]], bool] = lambda args: True) -> None:
    """Wrap ``owner.name``: the real method until tracker step ``step``, then ``fail(original, self, args)``."""
    original = getattr(owner, name)

    def wrapper(self: Any, *args: Any, **kwargs: Any) -> Any:
        if _steps["count"] >= step and when(args):
            return fail(original, self, args)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(owner, name, wrapper)


def raising(owner: Any, name: str, step: int, exc: BaseException,
            when: Callable[[tuple[Any, ...]], bool] = lambda args: True) -> Patch:
    def fail(original: Any, self: Any, args: tuple[Any, ...]) -> Any:
        raise exc
    return lambda mp: _from_step(mp, owner, name, step, fail, when)


def frozen_pose(step: int) -> Patch:
    """The pose source keeps returning one sample: what a killed simulator or a dead bus look like."""
    held: dict[str, Any] = {}

    def fail(original: Any, self: Any, args: tuple[Any, ...]) -> Any:
        if "sample" not in held:
            held["sample"] = original(self)
        return held["sample"]
    return lambda mp: (held.clear(), _from_step(mp, WheelOdometry, "latest", step, fail))[-1]


def paused_pose(step: int, pause_s: float) -> Patch:
    """The pose stops for ``pause_s`` (longer than the hold, shorter than stale), then goes on."""
    held: dict[str, Any] = {}

    def fail(original: Any, self: Any, args: tuple[Any, ...]) -> Any:
        now = time.monotonic()
        if "since" not in held:
            held["since"], held["sample"] = now, original(self)
        return held["sample"] if now - held["since"] < pause_s else original(self)
    return lambda mp: (held.clear(), _from_step(mp, WheelOdometry, "latest", step, fail))[-1]


def network_down(step: int) -> Patch:
    """Every send on the virtual bus fails as on a downed interface (ENETDOWN), for both ends."""
    return raising(VirtualBus, "send", step,
                   can.CanOperationError("[Errno 100] Network is down", error_code=errno.ENETDOWN))


def sigterm_at_step(step: int) -> Patch:
    fired = {"done": False}

    def fail(original: Any, self: Any, args: tuple[Any, ...]) -> Any:
        if not fired["done"]:
            fired["done"] = True
            os.kill(os.getpid(), signal.SIGTERM)
        return original(self, *args)
    def patch(mp: pytest.MonkeyPatch) -> None:
        fired["done"] = False
        _from_step(mp, Observer, "write", step, fail)
    return patch


def background_task_fails(after_s: float) -> Patch:
    def patch(mp: pytest.MonkeyPatch) -> None:
        import asyncio

        original = OdriveCanLink.run

        async def run(self: OdriveCanLink) -> None:
            inner = asyncio.ensure_future(original(self))
            await asyncio.sleep(after_s)
            inner.cancel()
            raise RuntimeError("injected: the CAN receive task broke")
        mp.setattr(OdriveCanLink, "run", run)
    return patch


SIM_FAULTS = [
    ("axis-left", "node 0 (left) reports axis error"),
    ("axis-right", "node 1 (right) reports axis error"),
    ("stall-left", "left wheel not following"),
    ("stall-right", "right wheel not following"),
    # A silent node stops both its estimates and its heartbeats: whichever limit a stalled
    # cycle finds passed first names it.
    ("silent-left", "pose stale|node 0 (left): no heartbeat"),
    ("silent-right", "pose stale|node 1 (right): no heartbeat"),
    ("idle-left", "left closed-loop control on its own"),
    ("idle-right", "left closed-loop control on its own"),
    # A rebooting axis is silent for a second, as a silent node is: the same two limits race.
    ("reboot-left", "pose stale|node 0 (left): no heartbeat"),
    ("reboot-right", "pose stale|node 1 (right): no heartbeat"),
]

CASES: list[Case] = [
    *(Case(f"sim {kind}@{at}", cause, EXIT_FAILSAFE, faults=(f"{kind}@{at}",))
      for kind, cause in SIM_FAULTS for at in (1.5, 3.0)),
    Case("sim bad-frames", "path finished", EXIT_OK, faults=("bad-frames:100@1.5",)),
    Case("sim bad-frames twice", "path finished", EXIT_OK, faults=("bad-frames:20@1.0", "bad-frames:20@2.5")),
    Case("silent-left with a lenient stale limit: heartbeat", "no heartbeat", EXIT_FAILSAFE,
         faults=("silent-left@2.0",), config={"failsafe": {"pose_stale_s": 5.0}}),
    Case("reboot with a lenient heartbeat: pose lost", "pose lost", EXIT_FAILSAFE, faults=("reboot-left@2.0",),
         config={"can": {"heartbeat_timeout_s": 5.0},
                 "failsafe": {"pose_stale_s": 5.0, "wheel_follow_time_s": 5.0}}),
    Case("exception in the reference", "internal error in the reference: ExpressionError", EXIT_INTERNAL,
         patch=raising(PlannedWaypointPath, "planned_speed", 150,
                       ExpressionError("reference.x: at u = 1.5: math range"))),
    Case("exception in the reference early", "internal error in the reference: ZeroDivisionError", EXIT_INTERNAL,
         patch=raising(PlannedWaypointPath, "planned_speed", 5, ZeroDivisionError("float division by zero"))),
    Case("exception in the paper's reference", "internal error in the reference: OverflowError", EXIT_INTERNAL,
         patch=raising(WaypointPath, "ramped_speed", 150, OverflowError("math range error")),
         config={"control": {"path": {"kind": "waypoints", "points": [[0.0, 0.0], [3.0, 0.0]], "v0_mps": 0.8,
                                      "profile": "paper"}}}),
    Case("exception in the controller", "internal error in the controller: OverflowError", EXIT_INTERNAL,
         patch=raising(DiscretePathController, "step", 150, OverflowError("math range error"))),
    Case("exception in the driver's send", "internal error in the driver odrive/wheels: OSError", EXIT_INTERNAL,
         patch=raising(OdriveCanLink, "send_to_axis", 150, OSError(errno.EIO, "Input/output error"))),
    Case("exception in the driver's fault()", "internal error in the driver odrive/wheels: KeyError", EXIT_INTERNAL,
         patch=raising(OdriveCanLink, "axis", 150, KeyError("left"))),
    Case("exception in the driver's feedback()", "internal error in the driver odrive/wheels", EXIT_INTERNAL,
         patch=raising(OdriveCanLink, "axes", 150, ValueError("broken feedback"))),
    Case("exception in the pose source", "internal error in the pose source wheel_odometry", EXIT_INTERNAL,
         patch=raising(WheelOdometry, "latest", 150, RuntimeError("odometry broke"))),
    Case("exception in the recorder's step", "internal error in the recorder: RuntimeError", EXIT_INTERNAL,
         patch=raising(Recorder, "write_step", 150, RuntimeError("recorder queue broke"))),
    Case("exception in the recorder's write", "internal error in the recorder: RuntimeError", EXIT_INTERNAL,
         patch=raising(Recorder, "write", 150, RuntimeError("recorder write broke"),
                       when=lambda args: args[0] == "/wheels/command"),
         log_commands_complete=False),
    Case("a background task fails", "internal error in the task", EXIT_INTERNAL,
         patch=background_task_fails(3.0)),
    Case("frozen pose (simulator killed)", "pose stale", EXIT_FAILSAFE, patch=frozen_pose(150),
         never_grow_after_freeze=True),
    Case("frozen pose, lenient stale limit", "pose stale", EXIT_FAILSAFE, patch=frozen_pose(150),
         config={"failsafe": {"pose_stale_s": 1.5}}, never_grow_after_freeze=True),
    Case("pose paused for longer than the hold", "path finished", EXIT_OK, patch=paused_pose(150, 0.2)),
    Case("pose paused twice", "path finished", EXIT_OK, patch=paused_pose(100, 0.18)),
    Case("CAN interface down", "is down since", EXIT_FAILSAFE, patch=network_down(150)),
    Case("receive lag over its bound", "receive path is", EXIT_FAILSAFE,
         config={"can": {"max_receive_lag_s": 1e-7}}),
    Case("SIGTERM while tracking early", "SIGTERM", EXIT_OK, patch=sigterm_at_step(30)),
    Case("SIGTERM at speed", "SIGTERM", EXIT_OK, patch=sigterm_at_step(200)),
    Case("SIGTERM near the end", "SIGTERM", EXIT_OK, patch=sigterm_at_step(330)),
    Case("path finished", "path finished", EXIT_OK),
]


def test_the_suite_has_at_least_40_cases() -> None:
    assert len(CASES) >= 40


def _read_log(directory: Path) -> dict[str, list[dict[str, Any]]]:
    topics: dict[str, list[dict[str, Any]]] = {}
    for path in sorted(directory.glob("*.mcap")):
        with path.open("rb") as file:
            for _, channel, message in make_reader(file).iter_messages():
                topics.setdefault(channel.topic, []).append(json.loads(message.data))
    return topics


def assert_commands_finite_and_within_limits(observer: Observer, config: DaemonConfig) -> None:
    limits = config.rover.limits
    R = config.rover.wheel_radius_m
    for command in observer.topic("/wheels/command"):
        values = [command[k] for k in ("v_mps", "w_radps", "left_radps", "right_radps")]
        assert all(math.isfinite(v) for v in values), command
        assert abs(command["v_mps"]) <= limits.max_speed_mps + 1e-9, command
        assert abs(command["w_radps"]) <= limits.max_turn_rate_radps + 1e-9, command
        for side in ("left_radps", "right_radps"):
            assert abs(command[side]) * R <= limits.max_wheel_speed_mps + 1e-6, command


def assert_never_grow_after_freeze(observer: Observer, config: DaemonConfig) -> None:
    """Once the pose stops moving, |v| and |w| only shrink."""
    frozen_at = max(step.pose_measured_monotonic_s for step in observer.steps)  # the sample it froze on
    after = [c for c in observer.topic("/wheels/command")
             if c["t_monotonic_s"] > frozen_at + config.failsafe.pose_hold_s + 0.02]
    assert after
    for previous, command in itertools.pairwise(after):
        assert abs(command["v_mps"]) <= abs(previous["v_mps"]) + 1e-9, (previous, command)
        assert abs(command["w_radps"]) <= abs(previous["w_radps"]) + 1e-9, (previous, command)


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_fault(case: Case, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) \
        -> None:
    _count_steps(monkeypatch)
    if case.patch is not None:
        case.patch(monkeypatch)
    # A stale limit with room for a shared machine's hiccups (the simulator shares the daemon's event
    # loop here); the cases about staleness set their own.
    data = merge(straight_config(recorder={"enabled": True, "directory": str(tmp_path)},
                                 failsafe={"pose_stale_s": 0.4}), case.config)
    summary, observer, config = run(data, faults=case.faults)
    printed = capsys.readouterr().out

    # The cause is named, and the exit code says what kind of ending it was.
    named = [summary.ended_by, *summary.failsafes]
    causes = case.cause.split("|")
    assert any(cause in text for text in named for cause in causes), (case.cause, named)
    assert summary.exit_code == case.exit_code, (summary.exit_code, named)

    # No non-finite or over-limit command; every exit decelerates within the limits, to zero.
    assert_commands_finite_and_within_limits(observer, config)
    assert_commands_within_acceleration_limits(observer, config)
    if case.never_grow_after_freeze:
        assert_never_grow_after_freeze(observer, config)

    # The summary is complete: returned, printed, recorded; and the log has the run's story.
    assert summary.ended_by and summary.states[-1][1] == "idle", summary.states
    assert f"run ended: {summary.ended_by} (exit code {summary.exit_code})" in printed
    log = _read_log(tmp_path)
    recorded = log.get("/summary", [])
    assert len(recorded) == 1, list(log)
    assert recorded[0]["ended_by"] == summary.ended_by and recorded[0]["exit_code"] == summary.exit_code
    assert recorded[0]["failsafes"] == summary.failsafes
    assert log["/state"][-1]["to_state"] == "idle"
    if case.exit_code != EXIT_OK:
        assert any(cause in event["cause"] for event in log.get("/failsafe", []) for cause in causes), \
            log.get("/failsafe")
    if case.log_commands_complete:
        assert log.get("/wheels/command"), "no command was recorded"
        assert log["/wheels/command"][-1]["v_mps"] == 0.0
