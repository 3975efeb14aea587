"""The daemon's control loop and its state machine.

States, in the order a run goes through them (each transition is logged with
its reason and recorded on ``/state``)::

    waiting ──► arming ──► tracking ──► stopping ──► idle
      (devices    (closed loop   (one command     (decelerate within
       and a       or GUIDED,     per cycle)       the acceleration
       first pose) confirmed)                      limits, then disarm)

Every way out of ``tracking`` goes through ``stopping``: the path finished,
SIGTERM/SIGINT, a failsafe (stale pose, non-finite pose, a device fault, a
wheel that does not follow its command, a failed recorder when so configured),
or an internal error: an exception from any part (the reference, the
controller, a driver, the recorder, a background task) is caught, named by the
part it came from, recorded as a failsafe, and ends in the same smooth stop
(exit code 4). While the pose is older than ``failsafe.pose_hold_s`` the
commands ramp toward zero within the limits instead of being computed from a
pose that no longer moves.
A pilot takeover (the autopilot left GUIDED) is the one exception: the daemon
stops commanding at once and leaves the vehicle to the pilot.

The loop runs on an absolute monotonic schedule (no drift), counts overruns,
and integrates with the measured time between steps. It never blocks: all I/O
happens in the drivers' and the recorder's own tasks and threads. Its
``finally`` sends zero and disarms, whatever ended it.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import gc
import logging
import math
import time
from collections.abc import Awaitable, Callable, Coroutine
from dataclasses import dataclass, field
from typing import Any

from drivers.interfaces import Actuator, DriverError, PoseSource
from service.config import DaemonConfig
from service.failsafes import Ending, FailsafeMonitor, ProgressWatch
from service.recording.channels import feedback_message
from service.schedule import FixedRateSchedule
from service.sinks import NoTelemetry, Telemetry
from service.systemd import SystemdNotifier
from service.tracking.kinematics import wheel_speeds_from_twist
from service.tracking.limits import RoverLimits, apply_limits, ramp_down
from service.tracking.metrics import Metrics, MetricsAccumulator
from service.tracking.paths import Reference, WaypointPath
from service.tracking.telemetry import TrackerStep
from service.tracking.tracker import Tracker
from service.tracking.types import DriveCommand, Pose2D, PoseSample, Twist2D

log = logging.getLogger("neurotrack.runtime")


#: The rover is at rest below these measured speeds (noise of an EKF's velocity stays under them).
REST_SPEED_MPS = 0.03
REST_TURN_RADPS = 0.05


def at_rest(twist: Twist2D) -> bool:
    """The rover's measured speed and turn rate are below :data:`REST_SPEED_MPS`, :data:`REST_TURN_RADPS`."""
    return abs(twist.v_mps) < REST_SPEED_MPS and abs(twist.w_radps) < REST_TURN_RADPS


class State(enum.Enum):
    WAITING = "waiting"
    ARMING = "arming"
    TRACKING = "tracking"
    STOPPING = "stopping"
    IDLE = "idle"


#: Exit codes of ``neurotrack run``.
EXIT_OK = 0
EXIT_FAILSAFE = 1
EXIT_STARTUP = 3
EXIT_INTERNAL = 4


def part_of(exc: BaseException, default: str) -> str:
    """Which part of the daemon raised ``exc``: from the innermost project frame of its traceback."""
    part = default
    tb = exc.__traceback__
    while tb is not None:
        filename = tb.tb_frame.f_code.co_filename.replace("\\", "/")
        if "/service/tracking/paths" in filename:
            part = "the reference"
        elif "/service/tracking/" in filename:
            part = "the controller"
        elif "/drivers/" in filename:
            part = f"the driver {filename.rsplit('/drivers/', 1)[1].removesuffix('.py')}"
        elif "/service/recording/" in filename:
            part = "the recorder"
        tb = tb.tb_next
    return part


def describe_exception(exc: BaseException, default: str) -> str:
    return f"internal error in {part_of(exc, default)}: {type(exc).__name__}: {exc}"


class _GuardedTelemetry:
    """The loop's sink, never raising into the loop: the first exception is kept as the
    internal error that stops the run (a broken recorder must not leave the wheels turning)."""

    def __init__(self, inner: Telemetry, on_error: Callable[[str], None]) -> None:
        self.inner = inner
        self._on_error = on_error

    def write(self, topic: str, message: dict[str, Any], log_time_ns: int | None = None) -> None:
        try:
            self.inner.write(topic, message, log_time_ns)
        except Exception as exc:
            self._on_error(describe_exception(exc, "the recorder"))

    def write_step(self, step: TrackerStep) -> None:
        try:
            self.inner.write_step(step)
        except Exception as exc:
            self._on_error(describe_exception(exc, "the recorder"))

    @property
    def failed(self) -> object | None:
        try:
            return self.inner.failed
        except Exception as exc:
            return describe_exception(exc, "the recorder")


_start_up_frozen = False


def freeze_start_up_objects() -> None:
    """Once per process, when tracking first starts: move every object made so far (the modules, the
    DBC and MAVLink dialect, the config, the path) out of the cyclic collector's sight
    (:func:`gc.freeze`, which costs nothing: it links one list to another). They live as long as the
    process; a full collection walked all of them, some 50,000 objects and tens of milliseconds,
    which at 1 kHz is tens of missed periods at once. Reference counting still frees them; only a
    cycle among them would outlive its use. No collection first: on an 8x slower board that pause
    (a quarter of a second) left the CAN receive path behind the wire just as tracking began."""
    global _start_up_frozen
    if not _start_up_frozen:
        _start_up_frozen = True
        gc.freeze()


@dataclass
class RunSummary:
    exit_code: int
    ended_by: str
    metrics: Metrics | None
    failsafes: list[str] = field(default_factory=list)
    states: list[tuple[str, str, str]] = field(default_factory=list)
    overruns: int = 0
    cycles: int = 0
    tracker_steps: int = 0


class StartupError(Exception):
    """Devices or a first pose did not appear in time, or arming failed."""


class InternalError(Exception):
    """An exception from a part of the daemon (already described) before tracking began."""


#: Builds the reference once the links run (a mission needs the autopilot);
#: given the rover's first pose.
ReferenceFactory = Callable[[Pose2D], Awaitable[Reference]]


class ControlLoop:
    def __init__(self, config: DaemonConfig, pose_source: PoseSource, actuator: Actuator,
                 reference_factory: ReferenceFactory, *, telemetry: Telemetry | None = None,
                 notifier: SystemdNotifier | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self.pose_source = pose_source
        self.actuator = actuator
        self.reference_factory = reference_factory
        #: The first internal error (an exception from any part), which stops the run.
        self.internal_error: str | None = None
        self.telemetry: Telemetry = _GuardedTelemetry(telemetry or NoTelemetry(), self.report_internal_error)
        self.notifier = notifier or SystemdNotifier({})
        self.clock = clock
        self.limits: RoverLimits = config.rover.rover_limits()
        self.period_s = 1.0 / config.control.rate_hz
        self.state = State.IDLE
        self.stop_requested: str | None = None
        self.summary = RunSummary(exit_code=EXIT_OK, ended_by="", metrics=None)
        self._armed = False
        self._last_command = Twist2D(0.0, 0.0)
        self._last_command_s = clock()
        self._last_progress_s = -math.inf
        self.schedule = FixedRateSchedule(self.period_s, clock, self.notifier)
        if config.control.react_to_pose:
            pose_source.on_new_sample(self.schedule.wake)
        self.failsafes = FailsafeMonitor(config, pose_source, actuator, self.telemetry, lambda: self._last_command)
        self.progress_watch = ProgressWatch(config.failsafe.no_progress_s, config.rover.min_turn_radius_m)
        self._metrics = MetricsAccumulator()
        self._goal: Pose2D | None = None
        self._rest_distance_m: float | None = None
        self._last_feedback_s: float | None = None

    # --- the public face ----------------------------------------------------------

    def request_stop(self, reason: str) -> None:
        """Ask for a smooth stop (SIGTERM, SIGINT); safe to call from a signal handler."""
        if self.stop_requested is None:
            log.info("stop requested: %s", reason)
            self.stop_requested = reason

    def report_internal_error(self, cause: str) -> None:
        """Record an exception from a part of the daemon; the loop stops smoothly on it.
        Called by the guarded sinks and the background tasks; never raises."""
        if self.internal_error is None:
            self.internal_error = cause
            log.error("%s", cause)

    async def run(self) -> RunSummary:
        """The whole run: wait, arm, track, stop, idle. Returns its summary."""
        try:
            await self._run()
        except StartupError as exc:
            self._finish(EXIT_STARTUP, str(exc))
            log.error("start-up failed: %s", exc)
        except InternalError as exc:
            self._record_failsafe(str(exc))
            self._finish(EXIT_INTERNAL, str(exc))
        except Exception as exc:  # a part failed outside tracking: still a smooth stop below
            log.error("run failed", exc_info=True)
            cause = describe_exception(exc, "the runtime")
            self._record_failsafe(cause)
            self._finish(EXIT_INTERNAL, cause)
        finally:
            await self._safe_stop()
            self.summary.cycles, self.summary.overruns = self.schedule.cycles, self.schedule.overruns
        return self.summary

    # --- the run ----------------------------------------------------------------------

    async def _run(self) -> None:
        self._transition(State.WAITING, "starting")
        self.notifier.status("waiting for devices")
        startup_deadline = self.clock() + self.config.failsafe.startup_timeout_s
        await self._await_ticking(self.actuator.wait_available(), startup_deadline, "the actuator to be available")
        if self.stop_requested:
            return self._finish(EXIT_OK, self.stop_requested)
        first = await self._await_ticking(self._first_pose(), startup_deadline, "a first pose")
        if self.stop_requested or first is None:
            return self._finish(EXIT_OK, self.stop_requested or "stopped")
        log.info("first pose (%.3f, %.3f, %.3f) from %s", first.pose.x_m, first.pose.y_m, first.pose.theta_rad,
                 first.source or self.pose_source.name)
        # READY only now: the devices answered and the pose source gave a pose.
        self.notifier.ready(f"devices answered: {self.actuator.describe()}; pose from {self.pose_source.name}")
        try:
            reference = await self._await_ticking(self.reference_factory(first.pose), startup_deadline, "the path")
        except ValueError as exc:  # the path's own checks: a mission from the autopilot meets them only now
            raise StartupError(f"the path cannot be tracked: {exc}") from None
        while True:
            ended = await self._arm_and_track(reference)
            if ended is None:  # a takeover ended and we resume, on a pose that is trusted again
                sample = await self._await_ticking(self._first_pose(),
                                                   self.clock() + self.config.failsafe.startup_timeout_s,
                                                   "a trusted pose to resume on")
                if self.stop_requested or sample is None:
                    return self._finish(EXIT_OK, self.stop_requested or "stopped")
                assert isinstance(reference, WaypointPath)
                try:  # planning the rest fits its corners again: off the loop, the watchdog fed meanwhile
                    rest = await self._await_ticking(asyncio.to_thread(reference.remaining_from, sample.pose),
                                                     self.clock() + self.config.failsafe.startup_timeout_s,
                                                     "the rest of the path")
                except ValueError as exc:  # e.g. a car too near its next corner to make the turn
                    log.error("cannot resume after the takeover: %s", exc)
                    return self._finish(EXIT_FAILSAFE, f"cannot resume after the takeover: {exc}")
                if rest is None:
                    return self._finish(EXIT_OK, self.stop_requested or "stopped")
                reference = rest
                continue
            return

    async def _arm_and_track(self, reference: Reference) -> Ending | None:
        """Arm, track, stop. Returns how it ended, or None to resume after a takeover."""
        self._transition(State.ARMING, "devices and pose ready")
        # Counted as armed from the first request on, so that whatever interrupts
        # arming (a timeout, a signal, a half-armed pair of axes) ends in a disarm.
        self._armed = True
        try:
            await self._await_ticking(self.actuator.arm(), self.clock() + self.config.failsafe.startup_timeout_s,
                                      "arming")
        except DriverError as exc:
            raise StartupError(f"arming failed: {exc}") from exc
        if self.stop_requested:
            await self._disarm()
            self._transition(State.IDLE, self.stop_requested)
            self._finish(EXIT_OK, self.stop_requested)
            return Ending(self.stop_requested, "stop_request")
        tracker = Tracker(reference, self.config.control.controller.build(), self.limits)
        tracker.last_command = self._last_command
        self._transition(State.TRACKING, f"armed; tracking a {reference.kind} reference")
        ending = await self._track(tracker)
        if ending.kind in ("failsafe", "takeover", "internal"):
            self._record_failsafe(ending.cause)
        if ending.kind == "takeover":
            # Someone else has control: no ramp, no disarm, no mode change on their behalf.
            self._armed = False
            self._last_command = Twist2D(0.0, 0.0)
            self._transition(State.IDLE, ending.cause)
            if self.config.failsafe.resume_after_takeover and isinstance(reference, WaypointPath):
                self._transition(State.WAITING, "takeover: waiting for control to come back to resume the path")
                await self._await_ticking(self._takeover_over(), math.inf, "control to come back")
                if not self.stop_requested:
                    return None
            self._finish(EXIT_FAILSAFE, ending.cause)
            return ending
        await self._stop_smoothly(ending)
        return ending

    async def _track(self, tracker: Tracker) -> Ending:
        """Track until something ends it."""
        freeze_start_up_objects()
        t0 = self.clock()
        finished_at: float | None = None
        self._goal = tracker.reference.goal
        self.progress_watch.reset()
        self.schedule.restart(t0)
        while True:
            now = await self.schedule.wait_for_deadline()
            try:
                sample = self.pose_source.latest()
            except Exception as exc:
                log.error("the pose source failed", exc_info=True)
                return Ending(describe_exception(exc, f"the pose source {self.pose_source.name}"), "internal")
            try:
                failure = self.failsafes.check(now, sample)
            except Exception as exc:
                log.error("failsafe checks failed", exc_info=True)
                return Ending(describe_exception(exc, "the failsafe checks"), "internal")
            if failure is not None:
                return failure
            if self.internal_error is not None:
                return Ending(self.internal_error, "internal")
            assert sample is not None
            if self.failsafes.pose_held(now, sample):
                # No new pose: never compute a command from a frozen one; ramp toward zero.
                target = ramp_down(self._last_command, now - self._last_command_s, self.limits)
                self._send(target.v_mps, target.w_radps, now)
                tracker.last_command = target
                continue
            pose = sample.pose
            if not (math.isfinite(pose.x_m) and math.isfinite(pose.y_m) and math.isfinite(pose.theta_rad)
                    and math.isfinite(sample.measured_monotonic_s)):
                return Ending(f"bad pose from {self.pose_source.name}: not finite: {pose}", "failsafe")
            try:
                step = tracker.step(now - t0, sample.pose, sample.measured_monotonic_s)
            except Exception as exc:  # the pose is finite: the reference or the controller failed
                log.error("tracker step failed", exc_info=True)
                return Ending(describe_exception(exc, "the tracker"), "internal")
            # The last stage before the wheels: from the command actually sent before, over the time
            # actually elapsed (a no-op while every cycle steps the tracker; after a hold on a stale
            # pose the tracker's own limiter would count the held time as time to accelerate).
            final = apply_limits(step.v_c_mps, step.w_c_radps, self._last_command,
                                 max(now - self._last_command_s, 0.0), self.limits)
            sent = final.twist
            if (sent.v_mps, sent.w_radps) != (step.v_c_mps, step.w_c_radps):
                # The step records what was sent, so its metrics judge the wheels' real commands.
                step.v_c_mps, step.w_c_radps = sent.v_mps, sent.w_radps
                step.wheels = wheel_speeds_from_twist(sent.v_mps, sent.w_radps, self.config.rover.wheel_radius_m,
                                                      self.config.rover.track_width_m)
                step.limited_by = tuple(dict.fromkeys(step.limited_by + final.limited_by))
            tracker.last_command = sent
            self._send(sent.v_mps, sent.w_radps, now)
            self.telemetry.write_step(step)
            self._record_feedback()
            self._metrics.add(step)
            self.summary.tracker_steps += 1
            self._progress(now, step)
            stalled = self.progress_watch.check(step)
            if stalled is not None:
                return stalled
            if step.finished:
                finished_at = now if finished_at is None else finished_at
                goal = tracker.reference.goal
                distance_m = math.hypot(goal.x_m - sample.pose.x_m, goal.y_m - sample.pose.y_m)
                # Done when the rover is at rest by its own measurement (not by the command: an
                # actuator that lags still moves after a zero command) within the tolerance.
                if distance_m < self.config.control.goal_tolerance_m and at_rest(sample.twist):
                    return Ending(f"path finished ({distance_m:.3f} m from the goal, at rest)", "finished")
                if (distance_m < self.config.control.goal_tolerance_m
                        and now - finished_at > self.config.control.finish_timeout_s):
                    return Ending(f"path finished ({distance_m:.3f} m from the goal; not at rest after "
                                  f"{self.config.control.finish_timeout_s:.0f} s: "
                                  f"{sample.twist.v_mps:.2f} m/s measured)", "finished")
                if now - finished_at > self.config.control.finish_timeout_s:
                    return Ending(f"path finished but the rover is still {distance_m:.2f} m from the goal "
                                  f"after {self.config.control.finish_timeout_s:.0f} s (a rover beside its goal "
                                  "cannot close a lateral error at a stop: give the last leg more length)",
                                  "failsafe")
            if self.stop_requested:
                return Ending(self.stop_requested, "stop_request")

    async def _stop_smoothly(self, ending: Ending) -> None:
        """Decelerate to zero within the acceleration limits, then disarm."""
        cause = ending.cause
        self._transition(State.STOPPING, cause)
        started = self.clock()
        self.schedule.restart(started)
        await self._ramp_to_zero(started)
        self._send(0.0, 0.0, self.clock())
        try:
            await self._wait_at_rest(started)
        except Exception:  # a broken pose source must not keep the axes from being disarmed
            log.error("waiting for the rover to be at rest failed", exc_info=True)
        await self._disarm()
        self._transition(State.IDLE, f"stopped: {cause}")
        exit_code = {"failsafe": EXIT_FAILSAFE, "internal": EXIT_INTERNAL}.get(ending.kind, EXIT_OK)
        self._finish(exit_code, cause)

    async def _ramp_to_zero(self, started: float) -> None:
        """Commands from the last one to zero within the acceleration limits, one per cycle."""
        while self._last_command != Twist2D(0.0, 0.0):
            now = await self.schedule.wait_for_deadline()
            if now - started > self.config.failsafe.stop_timeout_s:
                log.warning("smooth stop took longer than %.1f s; idling the axes", self.config.failsafe.stop_timeout_s)
                break
            target = ramp_down(self._last_command, now - self._last_command_s, self.limits)
            self._send(target.v_mps, target.w_radps, now)
            with contextlib.suppress(Exception):
                self._record_feedback()

    async def _wait_at_rest(self, started: float) -> None:
        """Hold zero until the rover measures itself at rest (its actuator lags the command), so that
        what follows (disarm, HOLD on an autopilot) comes after the stop; then note where it rests."""
        while True:
            sample = self.pose_source.latest()
            if sample is None or at_rest(sample.twist) or self.pose_source.fault() is not None:
                break
            now = await self.schedule.wait_for_deadline()
            if now - started > self.config.failsafe.stop_timeout_s:
                log.warning("the rover still moves %.1f s after the stop began", now - started)
                break
            self._send(0.0, 0.0, now)
            self._record_feedback()
        sample = self.pose_source.latest()
        if sample is not None and self._goal is not None:
            self._rest_distance_m = math.hypot(self._goal.x_m - sample.pose.x_m, self._goal.y_m - sample.pose.y_m)

    # --- pieces -----------------------------------------------------------------------

    async def _await_ticking(self, awaitable: Awaitable[Any], deadline_s: float, what: str) -> Any:
        """Await ``awaitable`` while feeding the watchdog and watching for a stop request."""
        task: asyncio.Future[Any] = asyncio.ensure_future(awaitable)
        try:
            while True:
                done, _ = await asyncio.wait({task}, timeout=0.1)
                self.notifier.feed_watchdog()
                if done:
                    return task.result()
                if self.stop_requested:
                    return None
                if self.internal_error is not None:
                    raise InternalError(self.internal_error)
                if self.clock() > deadline_s:
                    raise StartupError(f"timed out waiting for {what}: {self._awaited(what)}")
        finally:
            if not task.done():
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task

    def _awaited(self, what: str) -> str:
        """What exactly was awaited, for a start-up error: the devices by channel and id."""
        try:
            if "pose" in what:
                fault = self.pose_source.fault()
                return f"{self.pose_source.describe()}" + (f"; {fault.cause}" if fault else "")
            return self.actuator.describe()
        except Exception as exc:
            return describe_exception(exc, "a driver")

    async def _first_pose(self) -> PoseSample:
        while True:
            sample = self.pose_source.latest()
            fault = self.pose_source.fault()
            if fault is not None and fault.permanent:
                raise StartupError(f"{self.pose_source.name}: {fault.cause}")
            if sample is not None and fault is None:
                return sample
            await asyncio.sleep(self.period_s)

    async def _takeover_over(self) -> None:
        # fault() is a poll by design (the drivers own no events for the loop to wait on).
        while (fault := self.actuator.fault()) is not None and fault.takeover:  # noqa: ASYNC110
            await asyncio.sleep(self.period_s)

    def _send(self, v_mps: float, w_radps: float, now: float) -> None:
        """Send one command; ``now`` is the loop time the command was computed for."""
        twist = Twist2D(v_mps, w_radps)
        wheels = wheel_speeds_from_twist(v_mps, w_radps, self.config.rover.wheel_radius_m,
                                         self.config.rover.track_width_m)
        try:
            self.actuator.send(DriveCommand(twist, wheels))
        except Exception as exc:  # the loop goes on to stop smoothly; the ramp keeps being sent
            if self.internal_error is None:
                log.error("sending to %s failed", self.actuator.name, exc_info=True)
            self.report_internal_error(describe_exception(exc, f"the actuator {self.actuator.name}"))
        self._last_command = twist
        self._last_command_s = now
        self.telemetry.write("/wheels/command", {
            "t_monotonic_s": now, "state": self.state.value, "v_mps": v_mps, "w_radps": w_radps,
            "left_radps": wheels.left_radps, "right_radps": wheels.right_radps})

    def _record_feedback(self) -> None:
        feedback = self.actuator.feedback()
        if feedback is not None and feedback.measured_monotonic_s != self._last_feedback_s:
            self._last_feedback_s = feedback.measured_monotonic_s
            self.telemetry.write("/wheels/feedback", feedback_message(feedback))

    async def _disarm(self) -> None:
        if not self._armed:
            return
        self._armed = False
        try:
            await asyncio.wait_for(self.actuator.disarm(), timeout=3.0)
        except (TimeoutError, DriverError) as exc:
            log.error("disarming %s did not complete: %s", self.actuator.name, exc)

    async def _safe_stop(self) -> None:
        """Whatever ended the run (even cancellation): ramp to zero within the limits, then disarm."""
        if not self._armed:
            return
        log.warning("run ended while armed (%s): stopping and disarming", self.summary.ended_by or "cancelled")
        with contextlib.suppress(Exception):
            if self._last_command != Twist2D(0.0, 0.0):
                started = self.clock()
                self.schedule.restart(started)
                await asyncio.shield(self._ramp_to_zero(started))
        with contextlib.suppress(Exception):
            self._send(0.0, 0.0, self.clock())
        await asyncio.shield(self._disarm())
        self._transition(State.IDLE, "run ended while armed")

    def _record_failsafe(self, cause: str) -> None:
        self.summary.failsafes.append(cause)
        log.warning("failsafe: %s", cause)
        self.telemetry.write("/failsafe", {"t_monotonic_s": self.clock(), "cause": cause, "state": self.state.value})

    def _transition(self, to: State, reason: str) -> None:
        previous = self.state
        self.state = to
        self.summary.states.append((previous.value, to.value, reason))
        log.info("state %s -> %s: %s", previous.value, to.value, reason)
        self.telemetry.write("/state", {"t_monotonic_s": self.clock(), "from_state": previous.value,
                                        "to_state": to.value, "reason": reason})
        self.notifier.status(f"{to.value}: {reason}")

    def _progress(self, now: float, step: TrackerStep) -> None:
        if now - self._last_progress_s < 2.0:
            return
        self._last_progress_s = now
        log.info("tracking t=%5.1fs pose=(%6.2f, %6.2f, %5.2f) e=(%.2f, %.2f, %.2f) v=%.2f m/s w=%.2f rad/s",
                 step.t_s, step.pose.x_m, step.pose.y_m, step.pose.theta_rad, step.e_D_m, step.e_L_m,
                 step.e_theta_rad, step.v_c_mps, step.w_c_radps)

    def _finish(self, exit_code: int, ended_by: str) -> None:
        if self.summary.ended_by:
            return
        self.summary.exit_code = exit_code
        self.summary.ended_by = ended_by
        if self._metrics.count:
            self.summary.metrics = self._metrics.metrics()
            # Where the rover came to rest, measured after the stop (None if it never got there).
            self.summary.metrics["rest_distance_m"] = self._rest_distance_m


async def run_until_done(loop: ControlLoop, background: list[Coroutine[Any, Any, None]]) -> RunSummary:
    """Run the control loop with the background tasks (drivers' receive loops, an
    in-process simulator) in one task group; when the loop is done, cancel them.
    A background task that fails cancels the loop, whose ``finally`` still stops
    the wheels."""
    summary: RunSummary | None = None

    async def guarded(coroutine: Coroutine[Any, Any, None]) -> None:
        # A background task that fails is an internal error the loop stops smoothly on,
        # not a cancellation of the loop (which could only send zero at once).
        name = getattr(coroutine, "__qualname__", "background")
        try:
            await coroutine
        except Exception as exc:
            log.error("background task %s failed", name, exc_info=True)
            loop.report_internal_error(describe_exception(exc, f"the task {name}"))

    async with asyncio.TaskGroup() as group:
        tasks = [group.create_task(guarded(coroutine)) for coroutine in background]
        summary = await loop.run()
        for task in tasks:
            task.cancel()
    assert summary is not None
    return summary
