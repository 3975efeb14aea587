"""The autopilot's EKF pose as a pose source.

:class:`AutopilotPose` (a :class:`PoseSource`) asks for LOCAL_POSITION_NED and
ATTITUDE at a rate with MAV_CMD_SET_MESSAGE_INTERVAL, reads the acks (a rate
above 0.8 x the autopilot's SCHED_LOOP_RATE is refused, so it steps down and
reports the rate granted), pairs the two messages on ``time_boot_ms``, maps the
autopilot's clock onto ours, and reports an autopilot reboot as a fault.

Our local frame is MAVLink's local NED exactly, so x, y and yaw go straight in.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drivers.ardupilot.monitor import AutopilotMonitor
from drivers.ardupilot.rover import ekf_ready
from drivers.interfaces import DriverError, DriverTimeoutError, Fault, PoseSource
from drivers.mavlink import MavlinkLink, MavMessage, result_name
from service.tracking.types import Pose2D, PoseSample, Twist2D, wrap_angle_rad

log = logging.getLogger(__name__)

#: Intervals (µs) to fall back to when a rate is refused: the fastest ArduPilot
#: grants at SCHED_LOOP_RATE 400, 300, 200, 100, 50 Hz (0.8 x the loop rate, in whole
#: milliseconds as ArduPilot counts them), then slower ones.
_FALLBACK_INTERVALS_US = (4000, 5000, 7000, 13000, 25000, 50000, 100000, 200000, 500000, 1000000)


@dataclass(frozen=True, slots=True)
class _Position:
    time_boot_ms: int
    x_m: float
    y_m: float
    vx_mps: float
    vy_mps: float


@dataclass(frozen=True, slots=True)
class _Attitude:
    time_boot_ms: int
    yaw_rad: float
    yawspeed_radps: float


class _ClockOffset:
    """``receive_monotonic - time_boot`` minimised over a sliding window: the transport
    delay is never negative, so the smallest difference is the best estimate of the offset."""

    def __init__(self, window_s: float) -> None:
        self._window_s = window_s
        self._candidates: deque[tuple[float, float]] = deque()  # (receive time, offset), offsets increasing

    def add(self, receive_monotonic_s: float, time_boot_s: float) -> None:
        offset = receive_monotonic_s - time_boot_s
        while self._candidates and self._candidates[-1][1] >= offset:
            self._candidates.pop()
        self._candidates.append((receive_monotonic_s, offset))
        while self._candidates[0][0] < receive_monotonic_s - self._window_s:
            self._candidates.popleft()

    def clear(self) -> None:
        self._candidates.clear()

    @property
    def offset_s(self) -> float | None:
        return self._candidates[0][1] if self._candidates else None


class AutopilotPose(PoseSource):
    """The autopilot's EKF pose from LOCAL_POSITION_NED + ATTITUDE, on our monotonic clock.

    The position sample sets the time; the attitude with the nearest
    ``time_boot_ms`` gives the heading (moved to the position's time with the
    yaw rate) and the yaw rate; the forward speed is the NED velocity rotated
    into the body. A pair further apart than ``max_pair_skew_s`` is dropped.

    A ``time_boot_ms`` that goes back by more than ``reboot_tolerance_s`` (less
    is taken as reordering, and dropped) is an autopilot reboot; so is its clock
    falling more than ``reboot_clock_jump_s`` behind ours (a reboot whose new
    ``time_boot_ms`` already exceeds the last one seen; a transport stalling that
    long looks the same, and recovers the same way). :meth:`fault` reports it
    until a fresh pair has arrived and the EKF reports ready again; the stream
    rates are asked for again.
    """

    def __init__(
        self,
        link: MavlinkLink,
        *,
        stream_rate_hz: float = 20.0,
        command_timeout_s: float = 1.0,
        command_retries: int = 3,
        max_pair_skew_s: float = 0.1,
        reboot_tolerance_s: float = 0.2,
        reboot_clock_jump_s: float = 5.0,
        offset_window_s: float = 10.0,
        ekf_status_rate_hz: float = 2.0,
        rate_check_period_s: float = 5.0,
        rate_measure_s: float = 2.0,
        min_stream_rate_hz: float | None = None,
        after_reboot: Callable[[], Awaitable[list[str]]] | None = None,
        name: str = "autopilot",
    ) -> None:
        if not stream_rate_hz > 0.0:
            raise ValueError(f"AutopilotPose: stream_rate_hz must be > 0, got {stream_rate_hz!r}")
        self.name = name
        self._link = link
        self._monitor = AutopilotMonitor(link)
        self.requested_rate_hz = stream_rate_hz
        self._command_timeout_s = command_timeout_s
        self._command_retries = command_retries
        self._max_pair_skew_ms = max_pair_skew_s * 1000.0
        self._reboot_tolerance_ms = reboot_tolerance_s * 1000.0
        self._reboot_clock_jump_s = reboot_clock_jump_s
        self._ekf_status_rate_hz = ekf_status_rate_hz
        self._rate_check_period_s = rate_check_period_s
        self._rate_measure_s = rate_measure_s
        self.min_stream_rate_hz = 0.5 * stream_rate_hz if min_stream_rate_hz is None else min_stream_rate_hz
        self._arrivals: dict[str, deque[float]] = {"LOCAL_POSITION_NED": deque(maxlen=512),
                                                   "ATTITUDE": deque(maxlen=512)}
        #: The rate each pose stream arrives at, as measured here (None before the first measurement).
        self.measured_rate_hz: dict[str, float | None] = {"LOCAL_POSITION_NED": None, "ATTITUDE": None}
        self._rate_fault: Fault | None = None
        self._clock = _ClockOffset(offset_window_s)
        self._attitudes: deque[_Attitude] = deque(maxlen=16)
        self._pending: _Position | None = None
        self._last_time_boot_ms: dict[str, int | None] = {"LOCAL_POSITION_NED": None, "ATTITUDE": None}
        self._latest: PoseSample | None = None
        self._reboot_fault: Fault | None = None
        self._reboot_monotonic_s: float | None = None
        self._ekf_seen_before_reboot = False
        self._rerequest = asyncio.Event()
        #: The rate granted per message (None until acked; None also if every rate was refused).
        self.granted_rate_hz: dict[str, float | None] = {"LOCAL_POSITION_NED": None, "ATTITUDE": None}
        self._counts = dict.fromkeys(
            ("poses", "unpaired", "out_of_order", "duplicates", "non_finite", "reboots", "rate_requests"), 0)
        link.subscribe("LOCAL_POSITION_NED", self._on_local_position)
        link.subscribe("ATTITUDE", self._on_attitude)
        self._after_reboot = after_reboot
        self._reboot_check_pending = False
        self._reboot_seen = asyncio.Event()
        link.add_service(f"{name}-streams", self._stream_service)
        if after_reboot is not None:
            link.add_service(f"{name}-after-reboot", self._after_reboot_service)

    # -- PoseSource

    def latest(self) -> PoseSample | None:
        return self._latest

    def fault(self) -> Fault | None:
        link_fault = self._link.fault()
        if link_fault is not None:  # named as what it is, before the pose goes stale
            return link_fault
        if self._rate_fault is not None:
            return self._rate_fault
        if self._reboot_fault is not None:
            return self._reboot_fault
        flags = self._monitor.ekf_flags
        ekf_t = self._monitor.ekf_monotonic_s
        if flags is not None and ekf_t is not None and time.monotonic() - ekf_t < 5.0 and not ekf_ready(flags):
            return Fault(f"autopilot EKF not ready (EKF_STATUS_REPORT flags 0x{flags:04x})")
        return None

    # -- Inspection

    @property
    def clock_offset_s(self) -> float | None:
        """Our monotonic time minus the autopilot's boot time, as estimated now."""
        return self._clock.offset_s

    def counters(self) -> dict[str, int]:
        return dict(self._counts)

    # -- Stream rates

    async def _stream_service(self) -> None:
        await self._monitor.wait_for(lambda: self._monitor.heartbeat_monotonic_s is not None)
        first = True
        while True:
            try:
                await self._request_streams()
                # What is granted is not what arrives (ArduPilot acks any rate, then caps it): measure.
                await asyncio.sleep(self._rate_measure_s)
                await self._act_on_measured_rates(at_start=first)
            except DriverTimeoutError as exc:
                log.warning("%s: %s; asking again in 2 s", self.name, exc)
                await asyncio.sleep(2.0)
                continue
            first = False
            self._rerequest.clear()
            while not self._rerequest.is_set():
                try:
                    await asyncio.wait_for(self._rerequest.wait(), self._rate_check_period_s)
                except TimeoutError:
                    self._check_stream_rate()

    def _measure(self, msg_type: str, window_s: float) -> float:
        """Arrivals per second of ``msg_type`` over the last ``window_s``."""
        now = time.monotonic()
        recent = [t for t in self._arrivals[msg_type] if t >= now - window_s]
        if len(recent) < 2:
            return 0.0
        return (len(recent) - 1) / max(recent[-1] - recent[0], 1e-6)

    async def _act_on_measured_rates(self, *, at_start: bool) -> None:
        for msg_type, msg_id in (("LOCAL_POSITION_NED", mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
                                 ("ATTITUDE", mavlink.MAVLINK_MSG_ID_ATTITUDE)):
            measured_hz = self._measure(msg_type, self._rate_measure_s)
            self.measured_rate_hz[msg_type] = measured_hz
            granted = self.granted_rate_hz[msg_type]
            log.info("%s: %s arrives at %.1f Hz (measured over %.1f s; asked %.1f Hz, granted %s)", self.name,
                     msg_type, measured_hz, self._rate_measure_s, self.requested_rate_hz,
                     f"{granted:.1f} Hz" if granted is not None else "none")
            if measured_hz < self.min_stream_rate_hz:
                granted_text = f"{granted:g} Hz" if granted is not None else "none"
                cause = (f"{msg_type} arrives at {measured_hz:.1f} Hz, below the minimum of "
                         f"{self.min_stream_rate_hz:g} Hz (mavlink.min_stream_rate_hz); asked "
                         f"{self.requested_rate_hz:g} Hz, granted {granted_text} (ArduPilot streams at most "
                         "0.8 x SCHED_LOOP_RATE, and a slow radio delivers less)")
                if at_start:
                    self._rate_fault = Fault(cause, permanent=True)
                log.error("%s: %s", self.name, cause)
                continue
            if granted is not None and measured_hz < 0.9 * granted:
                # Acked, but capped: ask for what arrives, so that what we believe is what we get.
                log.warning("%s: %s granted at %.1f Hz but arrives at %.1f Hz; stepping the request down to it",
                            self.name, msg_type, granted, measured_hz)
                stepped = await self._request_rate(msg_type, msg_id, measured_hz)
                self.granted_rate_hz[msg_type] = stepped if stepped is None else min(stepped, measured_hz)

    def _check_stream_rate(self) -> None:
        measured_hz = self._measure("LOCAL_POSITION_NED", self._rate_check_period_s)
        self.measured_rate_hz["LOCAL_POSITION_NED"] = measured_hz
        granted = self.granted_rate_hz["LOCAL_POSITION_NED"]
        if granted is not None and measured_hz < 0.5 * granted:
            log.warning("%s: LOCAL_POSITION_NED arrives at %.1f Hz, %.1f Hz was granted; asking again "
                        "(a GCS may have changed the stream rates)", self.name, measured_hz, granted)
            self._rerequest.set()

    async def _request_streams(self) -> None:
        self._counts["rate_requests"] += 1
        for msg_type, msg_id in (("LOCAL_POSITION_NED", mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
                                 ("ATTITUDE", mavlink.MAVLINK_MSG_ID_ATTITUDE)):
            self.granted_rate_hz[msg_type] = await self._request_rate(msg_type, msg_id, self.requested_rate_hz)
        if self._ekf_status_rate_hz > 0.0:
            interval_us = round(1e6 / self._ekf_status_rate_hz)
            result = await self._link.command_long(
                mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT, interval_us),
                timeout_s=self._command_timeout_s, retries=self._command_retries)
            if result != mavlink.MAV_RESULT_ACCEPTED:
                log.warning("%s: EKF_STATUS_REPORT at %.1f Hz refused (%s)", self.name,
                            self._ekf_status_rate_hz, result_name(result))

    async def _request_rate(self, msg_type: str, msg_id: int, rate_hz: float) -> float | None:
        first_us = max(1000, round(1e6 / rate_hz))
        candidates = [first_us] + [us for us in _FALLBACK_INTERVALS_US if us > first_us]
        refusals: list[str] = []
        for interval_us in candidates:
            result = await self._link.command_long(
                mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, interval_us),
                timeout_s=self._command_timeout_s, retries=self._command_retries)
            if result == mavlink.MAV_RESULT_ACCEPTED:
                granted_hz = 1e6 / interval_us
                if refusals:
                    log.warning("%s: %s at %.1f Hz refused (%s); granted %.1f Hz "
                                "(ArduPilot streams at most 0.8 x SCHED_LOOP_RATE)",
                                self.name, msg_type, rate_hz, ", ".join(refusals), granted_hz)
                else:
                    log.info("%s: %s streams at %.1f Hz", self.name, msg_type, granted_hz)
                return granted_hz
            refusals.append(f"{1e6 / interval_us:.1f} Hz: {result_name(result)}")
        log.error("%s: the autopilot refused every rate for %s (%s); it streams at its default rate",
                  self.name, msg_type, ", ".join(refusals))
        return None

    # -- Messages

    def _accept_time(self, msg_type: str, time_boot_ms: int, receive_monotonic_s: float) -> bool:
        last = self._last_time_boot_ms[msg_type]
        if last is not None:
            if time_boot_ms == last:
                self._counts["duplicates"] += 1
                return False
            if time_boot_ms < last:
                if last - time_boot_ms <= self._reboot_tolerance_ms:
                    self._counts["out_of_order"] += 1
                    return False
                self._on_reboot(f"{msg_type} time_boot_ms went back from {last} to {time_boot_ms}")
        offset_s = self._clock.offset_s
        if offset_s is not None:
            jump_s = (receive_monotonic_s - time_boot_ms / 1000.0) - offset_s
            if jump_s > self._reboot_clock_jump_s:
                # Its clock fell behind ours by seconds: it restarted (a fast reboot whose
                # time_boot_ms has already passed the last one we saw).
                self._on_reboot(f"its clock fell {jump_s:.1f} s behind ours ({msg_type} time_boot_ms "
                                f"{time_boot_ms})")
        self._last_time_boot_ms[msg_type] = time_boot_ms
        return True

    def _on_reboot(self, why: str) -> None:
        self._counts["reboots"] += 1
        refused = self._reboot_fault if self._reboot_fault is not None and self._reboot_fault.permanent else None
        self._reboot_fault = refused or Fault(
            f"autopilot rebooted ({why}); pose not trusted until a fresh pose and a ready EKF"
            + (", and mission and origin read again and compared" if self._after_reboot is not None else ""))
        log.warning("%s: autopilot rebooted (%s)", self.name, why)
        self._reboot_monotonic_s = time.monotonic()
        self._ekf_seen_before_reboot = self._monitor.ekf_flags is not None
        self._last_time_boot_ms = dict.fromkeys(self._last_time_boot_ms)
        self._clock.clear()
        self._attitudes.clear()
        self._pending = None
        self._latest = None
        self._rerequest.set()
        if self._after_reboot is not None and refused is None:
            self._reboot_check_pending = True
            self._reboot_seen.set()

    def _on_local_position(self, msg: MavMessage, t: float) -> None:
        if not (math.isfinite(msg.x) and math.isfinite(msg.y) and math.isfinite(msg.vx) and math.isfinite(msg.vy)):
            self._counts["non_finite"] += 1
            return
        time_boot_ms = int(msg.time_boot_ms)
        if not self._accept_time("LOCAL_POSITION_NED", time_boot_ms, t):
            return
        self._clock.add(t, time_boot_ms / 1000.0)
        self._arrivals["LOCAL_POSITION_NED"].append(t)
        if self._pending is not None:
            self._counts["unpaired"] += 1
        self._pending = _Position(time_boot_ms, float(msg.x), float(msg.y), float(msg.vx), float(msg.vy))
        self._try_emit()

    def _on_attitude(self, msg: MavMessage, t: float) -> None:
        if not (math.isfinite(msg.yaw) and math.isfinite(msg.yawspeed)):
            self._counts["non_finite"] += 1
            return
        time_boot_ms = int(msg.time_boot_ms)
        if not self._accept_time("ATTITUDE", time_boot_ms, t):
            return
        self._clock.add(t, time_boot_ms / 1000.0)
        self._arrivals["ATTITUDE"].append(t)
        self._attitudes.append(_Attitude(time_boot_ms, float(msg.yaw), float(msg.yawspeed)))
        self._try_emit()

    def _try_emit(self) -> None:
        position = self._pending
        if position is None or not self._attitudes:
            return
        if self._attitudes[-1].time_boot_ms < position.time_boot_ms:
            return  # a closer attitude may still come
        self._pending = None
        # The attitude nearest in time (the first of equals), as min() with a key would pick it.
        attitude = self._attitudes[0]
        best_ms = abs(attitude.time_boot_ms - position.time_boot_ms)
        for candidate in self._attitudes:
            gap_ms = abs(candidate.time_boot_ms - position.time_boot_ms)
            if gap_ms < best_ms:
                attitude, best_ms = candidate, gap_ms
        skew_ms = position.time_boot_ms - attitude.time_boot_ms
        offset_s = self._clock.offset_s
        if abs(skew_ms) > self._max_pair_skew_ms or offset_s is None:
            self._counts["unpaired"] += 1
            return
        yaw_rad = wrap_angle_rad(attitude.yaw_rad + attitude.yawspeed_radps * skew_ms / 1000.0)
        v_mps = position.vx_mps * math.cos(yaw_rad) + position.vy_mps * math.sin(yaw_rad)
        self._latest = PoseSample(
            pose=Pose2D(position.x_m, position.y_m, yaw_rad),
            twist=Twist2D(v_mps, attitude.yawspeed_radps),
            measured_monotonic_s=position.time_boot_ms / 1000.0 + offset_s,
            source=self.name,
        )
        self._counts["poses"] += 1
        self._announce_sample()
        if self._reboot_fault is not None and self._trusted_again():
            log.info("%s: pose trusted again after the autopilot reboot", self.name)
            self._reboot_fault = None

    async def _after_reboot_service(self) -> None:
        """After each reboot, once the EKF is ready again: compare mission and origin with the start's."""
        assert self._after_reboot is not None
        while True:
            await self._reboot_seen.wait()
            self._reboot_seen.clear()
            await self._monitor.wait_for(self._ekf_ready_since_reboot)
            while True:
                try:
                    changes = await self._after_reboot()
                    break
                except DriverError as exc:
                    log.info("%s: after the reboot, cannot read mission/origin yet (%s); again in 1 s",
                             self.name, exc)
                    await asyncio.sleep(1.0)
            if changes:
                self._reboot_fault = Fault(
                    "autopilot rebooted and " + "; ".join(changes) + ": not continuing in the old frame "
                    "(mavlink.after_reboot: take_new takes a new origin)", permanent=True)
                log.error("%s: %s", self.name, self._reboot_fault.cause)
            else:
                log.info("%s: after the reboot, mission and origin are those of the start", self.name)
            self._reboot_check_pending = False

    def _ekf_ready_since_reboot(self) -> bool:
        ekf_t = self._monitor.ekf_monotonic_s
        return (not self._ekf_seen_before_reboot
                or (ekf_t is not None and self._reboot_monotonic_s is not None
                    and ekf_t > self._reboot_monotonic_s and self._monitor.ekf_is_ready()))

    def _trusted_again(self) -> bool:
        if self._reboot_check_pending or (self._reboot_fault is not None and self._reboot_fault.permanent):
            return False
        if not self._ekf_seen_before_reboot:
            return True
        ekf_t = self._monitor.ekf_monotonic_s
        return (ekf_t is not None and self._reboot_monotonic_s is not None
                and ekf_t > self._reboot_monotonic_s and self._monitor.ekf_is_ready())

