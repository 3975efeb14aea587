"""ArduPilot Rover over MAVLink: its pose, guided velocity control, and its mission.

- :class:`AutopilotPose` (a :class:`PoseSource`) asks for LOCAL_POSITION_NED and
  ATTITUDE at a rate with MAV_CMD_SET_MESSAGE_INTERVAL, reads the acks (a rate
  above 0.8 x the autopilot's SCHED_LOOP_RATE is refused, so it steps down and
  reports the rate granted), pairs the two messages on ``time_boot_ms``, maps the
  autopilot's clock onto ours, and reports an autopilot reboot as a fault.
- :class:`GuidedVelocity` (an :class:`Actuator`) waits for the autopilot to be
  ready (heartbeat, EKF, pre-arm checks, an origin), sets GUIDED and arms when
  configured to (else waits for a pilot to), streams SET_POSITION_TARGET_LOCAL_NED
  in MAV_FRAME_BODY_NED with forward speed and yaw rate, and reports a pilot
  taking over or the heartbeat stopping.
- :func:`download_mission` fetches the mission; :func:`mission_to_local_polyline`
  reads the vehicle's origin and turns the waypoints into north/east metres
  about it (:func:`waypoints_to_local` is the conversion alone).

Our local frame is MAVLink's local NED exactly, so x, y and yaw go straight in.

The velocity type mask: ArduPilot Rover treats the velocity as ignored as soon as
*either* the VX or the VY ignore bit is set (its mask for "velocity ignored" is
VX|VY and it tests any bit), and likewise for position (X|Y) and acceleration
(AX|AY). So the target sends ``vy = 0`` with VX and VY *used*, ignores position,
VZ, acceleration and yaw, and uses the yaw rate. Setting VY_IGNORE would make
Rover turn on the spot at zero speed.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drivers.interfaces import (
    Actuator,
    DriverOperationError,
    DriverTimeoutError,
    Fault,
    PoseSource,
)
from drivers.mavlink.link import MavlinkLink, MavMessage, command_name, result_name
from service.tracking.types import DriveCommand, Pose2D, PoseSample, Twist2D, wrap_angle_rad

log = logging.getLogger(__name__)

# --- ArduPilot Rover facts -----------------------------------------------------------------

#: Rover's custom modes (HEARTBEAT.custom_mode, DO_SET_MODE param2).
MODE_MANUAL = 0
MODE_HOLD = 4
MODE_AUTO = 10
MODE_GUIDED = 15
ROVER_MODE_NAMES: dict[int, str] = {
    0: "MANUAL", 1: "ACRO", 3: "STEERING", 4: "HOLD", 5: "LOITER", 6: "FOLLOW", 7: "SIMPLE",
    8: "DOCK", 9: "CIRCLE", 10: "AUTO", 11: "RTL", 12: "SMART_RTL", 15: "GUIDED", 16: "INITIALISING",
}

#: SET_POSITION_TARGET_LOCAL_NED type mask for forward speed (vx, with vy = 0) and yaw rate:
#: position, vz, acceleration and yaw ignored; vx, vy and yaw_rate used (see the module doc).
TYPE_MASK_SPEED_AND_YAW_RATE = (
    mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
)

#: EKF_STATUS_REPORT flags that must all be set for a usable local position...
EKF_REQUIRED_FLAGS = mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_HORIZ | mavlink.EKF_POS_HORIZ_REL
#: ...and flags that must all be clear.
EKF_BAD_FLAGS = mavlink.EKF_CONST_POS_MODE | mavlink.EKF_UNINITIALIZED | mavlink.EKF_GPS_GLITCHING

#: Intervals (µs) to fall back to when a rate is refused: the fastest ArduPilot
#: grants at SCHED_LOOP_RATE 400, 300, 200, 100, 50 Hz (0.8 x the loop rate, in whole
#: milliseconds as ArduPilot counts them), then slower ones.
_FALLBACK_INTERVALS_US = (4000, 5000, 7000, 13000, 25000, 50000, 100000, 200000, 500000, 1000000)

#: ArduPilot's flat-earth conversion (Location::get_distance_NE / offset): metres per 1e-7 degree.
LOCATION_SCALING_FACTOR_M = 0.011131884502145034

_GLOBAL_FRAMES = frozenset({
    mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_INT,
    mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT,
    mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
})
#: NAV commands with a location that are not plain waypoints; skipping one changes the path.
_NAV_WITH_LOCATION = frozenset({
    mavlink.MAV_CMD_NAV_SPLINE_WAYPOINT, mavlink.MAV_CMD_NAV_LOITER_UNLIM, mavlink.MAV_CMD_NAV_LOITER_TURNS,
    mavlink.MAV_CMD_NAV_LOITER_TIME, mavlink.MAV_CMD_NAV_LOITER_TO_ALT, mavlink.MAV_CMD_NAV_LAND,
})


_STATUSTEXT_CHUNK_LEN = 50
_STATUSTEXT_MAX_CHUNKS = 8


def mode_name(custom_mode: int | None) -> str:
    if custom_mode is None:
        return "unknown"
    return ROVER_MODE_NAMES.get(custom_mode, f"mode {custom_mode}")


def ekf_ready(flags: int) -> bool:
    """True when an EKF_STATUS_REPORT's flags give a usable local position."""
    return (flags & EKF_REQUIRED_FLAGS) == EKF_REQUIRED_FLAGS and not flags & EKF_BAD_FLAGS


def _severity_level(severity: int) -> int:
    if severity <= mavlink.MAV_SEVERITY_ERROR:
        return logging.ERROR
    if severity == mavlink.MAV_SEVERITY_WARNING:
        return logging.WARNING
    if severity <= mavlink.MAV_SEVERITY_INFO:
        return logging.INFO
    return logging.DEBUG


# --- Geography -----------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class GeoOrigin:
    """A geodetic point as the autopilot reports it (degE7, mm) and where it came from."""

    lat_e7: int
    lon_e7: int
    alt_mm: int
    source: str

    @property
    def lat_deg(self) -> float:
        return self.lat_e7 * 1e-7

    @property
    def lon_deg(self) -> float:
        return self.lon_e7 * 1e-7


def global_to_local_ne(origin: GeoOrigin, lat_e7: int, lon_e7: int) -> tuple[float, float]:
    """North and east metres of a point about ``origin``, by ArduPilot's flat-earth formula
    (longitude scaled by the cosine of the mean latitude)."""
    north_m = (lat_e7 - origin.lat_e7) * LOCATION_SCALING_FACTOR_M
    dlon_e7 = lon_e7 - origin.lon_e7
    if dlon_e7 > 1_800_000_000:
        dlon_e7 -= 3_600_000_000
    elif dlon_e7 < -1_800_000_000:
        dlon_e7 += 3_600_000_000
    mean_lat_rad = math.radians(0.5 * (lat_e7 + origin.lat_e7) * 1e-7)
    east_m = dlon_e7 * LOCATION_SCALING_FACTOR_M * max(math.cos(mean_lat_rad), 0.01)
    return north_m, east_m


# --- What the autopilot says about itself --------------------------------------------------

class AutopilotMonitor:
    """Heartbeat, mode, arming, readiness and origin of the target autopilot, as reported."""

    def __init__(self, link: MavlinkLink, *, log_statustext: bool = False) -> None:
        self.heartbeat_monotonic_s: float | None = None
        self.custom_mode: int | None = None
        self.armed = False
        self.sys_status_monotonic_s: float | None = None
        self.prearm_healthy = False
        self.ekf_flags: int | None = None
        self.ekf_monotonic_s: float | None = None
        self.origin: GeoOrigin | None = None
        self.home: GeoOrigin | None = None
        self.statustexts: deque[tuple[float, int, str]] = deque(maxlen=20)
        self._log_statustext = log_statustext
        self._heartbeat_listeners: list[Callable[[], None]] = []
        self._changed = asyncio.Event()
        self._chunks: dict[int, list[str]] = {}
        link.subscribe("HEARTBEAT", self._on_heartbeat)
        link.subscribe("SYS_STATUS", self._on_sys_status)
        link.subscribe("EKF_STATUS_REPORT", self._on_ekf)
        link.subscribe("GPS_GLOBAL_ORIGIN", self._on_origin)
        link.subscribe("HOME_POSITION", self._on_home)
        link.subscribe("STATUSTEXT", self._on_statustext)

    async def wait_for(self, condition: Callable[[], bool]) -> None:
        """Return once ``condition()`` holds, re-checked after every report from the autopilot."""
        while not condition():
            self._changed.clear()
            await self._changed.wait()

    def on_heartbeat(self, listener: Callable[[], None]) -> None:
        """Call ``listener()`` after each autopilot heartbeat is taken in."""
        self._heartbeat_listeners.append(listener)

    def _on_heartbeat(self, msg: MavMessage, t: float) -> None:
        if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
            return  # a companion computer or a GCS sharing the component id, not the autopilot
        self.heartbeat_monotonic_s = t
        self.custom_mode = int(msg.custom_mode)
        self.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        self._changed.set()
        for listener in self._heartbeat_listeners:
            listener()

    def _on_sys_status(self, msg: MavMessage, t: float) -> None:
        self.sys_status_monotonic_s = t
        self.prearm_healthy = bool(msg.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK)
        self._changed.set()

    def _on_ekf(self, msg: MavMessage, t: float) -> None:
        self.ekf_flags = int(msg.flags)
        self.ekf_monotonic_s = t
        self._changed.set()

    def _on_origin(self, msg: MavMessage, t: float) -> None:
        self.origin = GeoOrigin(int(msg.latitude), int(msg.longitude), int(msg.altitude), "GPS_GLOBAL_ORIGIN")
        self._changed.set()

    def _on_home(self, msg: MavMessage, t: float) -> None:
        self.home = GeoOrigin(int(msg.latitude), int(msg.longitude), int(msg.altitude), "HOME_POSITION")
        self._changed.set()

    def _on_statustext(self, msg: MavMessage, t: float) -> None:
        text, severity = str(msg.text), int(msg.severity)
        chunk_id = int(getattr(msg, "id", 0))
        if chunk_id:
            # A long text in chunks of 50 characters; the last one is shorter (it holds a NUL).
            if chunk_id not in self._chunks and len(self._chunks) >= _STATUSTEXT_MAX_CHUNKS:
                self._chunks.pop(next(iter(self._chunks)))  # a text whose last chunk was lost
            parts = self._chunks.setdefault(chunk_id, [])
            parts.append(text)
            if len(text) >= _STATUSTEXT_CHUNK_LEN and len(parts) < _STATUSTEXT_MAX_CHUNKS:
                return
            text = "".join(self._chunks.pop(chunk_id))
        self.statustexts.append((t, severity, text))
        if self._log_statustext:
            log.log(_severity_level(severity), "autopilot says: %s", text)

    def heartbeat_age_s(self, now: float) -> float | None:
        return None if self.heartbeat_monotonic_s is None else now - self.heartbeat_monotonic_s

    def ekf_is_ready(self) -> bool:
        return self.ekf_flags is not None and ekf_ready(self.ekf_flags)

    def last_text(self, prefix: str) -> str | None:
        for _, _, text in reversed(self.statustexts):
            if text.startswith(prefix):
                return text
        return None

    def readiness_problems(self, now: float, heartbeat_timeout_s: float) -> list[str]:
        """Why the autopilot is not ready to be armed and driven; empty when it is."""
        problems: list[str] = []
        age = self.heartbeat_age_s(now)
        if age is None:
            problems.append("no autopilot heartbeat yet")
        elif age > heartbeat_timeout_s:
            problems.append(f"no autopilot heartbeat for {age:.1f} s")
        if self.sys_status_monotonic_s is None:
            problems.append("no SYS_STATUS yet")
        elif not (self.prearm_healthy or self.armed):
            prearm = self.last_text("PreArm")
            problems.append("pre-arm checks failing" + (f" ({prearm})" if prearm else ""))
        if self.ekf_flags is None:
            problems.append("no EKF_STATUS_REPORT yet")
        elif not ekf_ready(self.ekf_flags):
            problems.append(f"EKF not ready (flags 0x{self.ekf_flags:04x})")
        if self.origin is None and self.home is None:
            problems.append("no origin yet (GPS_GLOBAL_ORIGIN or HOME_POSITION)")
        return problems


# --- Pose ----------------------------------------------------------------------------------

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
        self._clock = _ClockOffset(offset_window_s)
        self._positions_since_check = 0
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
        link.add_service(f"{name}-streams", self._stream_service)

    # -- PoseSource

    def latest(self) -> PoseSample | None:
        return self._latest

    def fault(self) -> Fault | None:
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
        while True:
            try:
                await self._request_streams()
            except DriverTimeoutError as exc:
                log.warning("%s: %s; asking again in 2 s", self.name, exc)
                await asyncio.sleep(2.0)
                continue
            self._rerequest.clear()
            self._positions_since_check = 0
            while not self._rerequest.is_set():
                try:
                    await asyncio.wait_for(self._rerequest.wait(), self._rate_check_period_s)
                except TimeoutError:
                    self._check_stream_rate()

    def _check_stream_rate(self) -> None:
        granted = self.granted_rate_hz["LOCAL_POSITION_NED"]
        measured_hz = self._positions_since_check / self._rate_check_period_s
        self._positions_since_check = 0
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
        self._reboot_fault = Fault(
            f"autopilot rebooted ({why}); pose not trusted until a fresh pose and a ready EKF")
        log.warning("%s: %s", self.name, self._reboot_fault.cause)
        self._reboot_monotonic_s = time.monotonic()
        self._ekf_seen_before_reboot = self._monitor.ekf_flags is not None
        self._last_time_boot_ms = dict.fromkeys(self._last_time_boot_ms)
        self._clock.clear()
        self._attitudes.clear()
        self._pending = None
        self._latest = None
        self._rerequest.set()

    def _on_local_position(self, msg: MavMessage, t: float) -> None:
        values = (msg.x, msg.y, msg.vx, msg.vy)
        if not all(math.isfinite(v) for v in values):
            self._counts["non_finite"] += 1
            return
        time_boot_ms = int(msg.time_boot_ms)
        if not self._accept_time("LOCAL_POSITION_NED", time_boot_ms, t):
            return
        self._clock.add(t, time_boot_ms / 1000.0)
        self._positions_since_check += 1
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
        self._attitudes.append(_Attitude(time_boot_ms, float(msg.yaw), float(msg.yawspeed)))
        self._try_emit()

    def _try_emit(self) -> None:
        position = self._pending
        if position is None or not self._attitudes:
            return
        if self._attitudes[-1].time_boot_ms < position.time_boot_ms:
            return  # a closer attitude may still come
        self._pending = None
        attitude = min(self._attitudes, key=lambda a: abs(a.time_boot_ms - position.time_boot_ms))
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
        if self._reboot_fault is not None and self._trusted_again():
            log.info("%s: pose trusted again after the autopilot reboot", self.name)
            self._reboot_fault = None

    def _trusted_again(self) -> bool:
        if not self._ekf_seen_before_reboot:
            return True
        ekf_t = self._monitor.ekf_monotonic_s
        return (ekf_t is not None and self._reboot_monotonic_s is not None
                and ekf_t > self._reboot_monotonic_s and self._monitor.ekf_is_ready())


# --- Guided velocity -----------------------------------------------------------------------

class GuidedVelocity(Actuator):
    """Drives ArduPilot Rover in GUIDED with a forward speed and a yaw rate each cycle.

    With ``set_guided_and_arm`` the actuator sets GUIDED and arms itself;
    otherwise :meth:`arm` waits until a pilot has done both. Once commanding,
    a mode other than GUIDED or a disarm is a takeover: :meth:`fault` reports
    it (``takeover=True``) until the heartbeat shows GUIDED and armed again,
    and no target goes out until :meth:`arm` has succeeded again, so control
    handed back to us is taken up only when the daemon asks for it.
    """

    def __init__(
        self,
        link: MavlinkLink,
        *,
        set_guided_and_arm: bool = False,
        hold_on_stop: bool = True,
        heartbeat_timeout_s: float = 3.0,
        command_timeout_s: float = 1.0,
        command_retries: int = 3,
        arm_timeout_s: float = 10.0,
        pilot_timeout_s: float | None = None,
        origin_request_period_s: float = 2.0,
        name: str = "ardupilot_guided",
    ) -> None:
        self.name = name
        self._link = link
        self._monitor = AutopilotMonitor(link, log_statustext=True)
        self._monitor.on_heartbeat(self._check_takeover)
        self._set_guided_and_arm = set_guided_and_arm
        self._hold_on_stop = hold_on_stop
        self._heartbeat_timeout_s = heartbeat_timeout_s
        self._command_timeout_s = command_timeout_s
        self._command_retries = command_retries
        self._arm_timeout_s = arm_timeout_s
        self._pilot_timeout_s = pilot_timeout_s
        self._origin_request_period_s = origin_request_period_s
        self._commanding = False
        self._takeover: Fault | None = None
        self._counts = dict.fromkeys(("targets_sent", "targets_dropped", "targets_suppressed",
                                      "targets_non_finite"), 0)

    @property
    def monitor(self) -> AutopilotMonitor:
        return self._monitor

    @property
    def origin(self) -> GeoOrigin | None:
        """GPS_GLOBAL_ORIGIN when known, else HOME_POSITION, else None."""
        return self._monitor.origin or self._monitor.home

    def counters(self) -> dict[str, int]:
        return dict(self._counts)

    # -- Actuator

    async def wait_available(self) -> None:
        last_request_s = -math.inf
        last_report_s = time.monotonic()
        while True:
            now = time.monotonic()
            problems = self._monitor.readiness_problems(now, self._heartbeat_timeout_s)
            if not problems:
                log.info("%s: autopilot ready (mode %s, origin from %s)", self.name,
                         mode_name(self._monitor.custom_mode), self.origin.source if self.origin else "-")
                return
            heard = self._monitor.heartbeat_monotonic_s is not None
            if heard and self.origin is None and now - last_request_s >= self._origin_request_period_s:
                last_request_s = now
                self._request_message(mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN)
                self._request_message(mavlink.MAVLINK_MSG_ID_HOME_POSITION)
            if now - last_report_s >= 5.0:
                last_report_s = now
                log.info("%s: waiting for the autopilot: %s", self.name, "; ".join(problems))
            await asyncio.sleep(0.1)

    async def arm(self) -> None:
        if self._set_guided_and_arm:
            await self._set_guided_and_arm_now()
        else:
            await self._wait_for_pilot()
        self._takeover = None
        self._commanding = True
        log.info("%s: commanding the autopilot in GUIDED", self.name)

    def send(self, command: DriveCommand) -> None:
        v_mps, w_radps = command.twist.v_mps, command.twist.w_radps
        if not (math.isfinite(v_mps) and math.isfinite(w_radps)):
            self._counts["targets_non_finite"] += 1
            return
        if not self._commanding or self._takeover is not None:
            self._counts["targets_suppressed"] += 1
            return
        self._send_target(v_mps, w_radps)

    async def disarm(self) -> None:
        self._commanding = False
        try:
            self._send_target(0.0, 0.0)
            if self._hold_on_stop:
                result = await self._link.command_long(
                    mavlink.MAV_CMD_DO_SET_MODE, (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_HOLD),
                    timeout_s=min(self._command_timeout_s, 0.5), retries=2)
                if result == mavlink.MAV_RESULT_ACCEPTED:
                    log.info("%s: autopilot set to HOLD", self.name)
                else:
                    log.warning("%s: autopilot refused HOLD (%s)", self.name, result_name(result))
        except Exception as exc:  # best effort on a broken link: say so, never raise
            log.warning("%s: stopping the autopilot failed: %s", self.name, exc)

    def fault(self) -> Fault | None:
        age = self._monitor.heartbeat_age_s(time.monotonic())
        if age is None:
            return Fault("no autopilot heartbeat heard yet")
        if age > self._heartbeat_timeout_s:
            return Fault(f"autopilot heartbeat lost ({age:.1f} s without one, limit "
                         f"{self._heartbeat_timeout_s:g} s)")
        return self._takeover

    # -- Internals

    def _check_takeover(self) -> None:
        mode, armed = self._monitor.custom_mode, self._monitor.armed
        if self._takeover is not None:
            if mode == MODE_GUIDED and armed:
                log.info("%s: control handed back (GUIDED and armed again); targets resume after arm()", self.name)
                self._takeover = None
            return
        if not self._commanding:
            return
        if mode != MODE_GUIDED:
            self._takeover = Fault(f"pilot took over: mode {mode_name(mode)} (GUIDED left while commanding)",
                                   takeover=True)
        elif not armed:
            self._takeover = Fault("pilot took over: vehicle disarmed while commanding", takeover=True)
        if self._takeover is not None:
            self._commanding = False
            log.warning("%s: %s", self.name, self._takeover.cause)

    def _send_target(self, v_mps: float, w_radps: float) -> None:
        msg = self._link.mav.set_position_target_local_ned_encode(
            self._link.time_boot_ms(), self._link.target_system, self._link.target_component,
            mavlink.MAV_FRAME_BODY_NED, TYPE_MASK_SPEED_AND_YAW_RATE,
            0.0, 0.0, 0.0,          # x, y, z: ignored
            v_mps, 0.0, 0.0,        # vx forward, vy = 0 (used, see the module doc), vz ignored
            0.0, 0.0, 0.0,          # acceleration: ignored
            0.0, w_radps)           # yaw ignored, yaw rate (NED, clockwise positive)
        if self._link.send(msg):
            self._counts["targets_sent"] += 1
        else:
            self._counts["targets_dropped"] += 1

    def _request_message(self, msg_id: int) -> None:
        """Ask for one message (the ack is not awaited: the message itself is what counts)."""
        self._link.send(self._link.mav.command_long_encode(
            self._link.target_system, self._link.target_component, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
            msg_id, 0, 0, 0, 0, 0, 0))

    async def _command(self, command: int, params: Sequence[float], what: str) -> None:
        result = await self._link.command_long(command, params, timeout_s=self._command_timeout_s,
                                               retries=self._command_retries)
        if result != mavlink.MAV_RESULT_ACCEPTED:
            said = self._monitor.statustexts[-1][2] if self._monitor.statustexts else None
            raise DriverOperationError(
                f"{self.name}: the autopilot refused to {what}: {result_name(result)}"
                + (f" (it last said: {said!r})" if said else ""))

    async def _wait_for(self, condition: Callable[[], bool], what: str, timeout_s: float | None) -> None:
        try:
            async with asyncio.timeout(timeout_s):
                await self._monitor.wait_for(condition)
        except TimeoutError:
            raise DriverTimeoutError(
                f"{self.name}: {what} not confirmed by HEARTBEAT within {timeout_s:g} s "
                f"(mode {mode_name(self._monitor.custom_mode)}, armed {self._monitor.armed})") from None

    async def _set_guided_and_arm_now(self) -> None:
        monitor = self._monitor
        if monitor.custom_mode != MODE_GUIDED:
            await self._command(mavlink.MAV_CMD_DO_SET_MODE,
                                (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODE_GUIDED), "set GUIDED")
            self._request_message(mavlink.MAVLINK_MSG_ID_HEARTBEAT)  # confirm now, not at the next 1 Hz one
            await self._wait_for(lambda: monitor.custom_mode == MODE_GUIDED, "GUIDED", self._arm_timeout_s)
            log.info("%s: autopilot in GUIDED", self.name)
        self._send_target(0.0, 0.0)
        if not monitor.armed:
            await self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), "arm")
            self._request_message(mavlink.MAVLINK_MSG_ID_HEARTBEAT)
            await self._wait_for(lambda: monitor.armed, "arming", self._arm_timeout_s)
            log.info("%s: autopilot armed", self.name)
        if monitor.custom_mode != MODE_GUIDED:
            raise DriverOperationError(f"{self.name}: the autopilot left GUIDED while arming "
                                       f"(now {mode_name(monitor.custom_mode)})")

    async def _wait_for_pilot(self) -> None:
        monitor = self._monitor
        if monitor.custom_mode == MODE_GUIDED and monitor.armed:
            return
        log.info("%s: waiting for a pilot to set GUIDED and arm (now %s, %s)", self.name,
                 mode_name(monitor.custom_mode), "armed" if monitor.armed else "disarmed")
        await self._wait_for(lambda: monitor.custom_mode == MODE_GUIDED and monitor.armed,
                             "a pilot setting GUIDED and arming", self._pilot_timeout_s)


# --- Missions ------------------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class MissionItem:
    """One MISSION_ITEM_INT as the autopilot stores it.

    For global frames ``x``/``y`` are latitude/longitude in degE7 and ``z`` the
    altitude in metres; for local frames ``x``/``y`` are metres x 1e4.
    """

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float
    mission_type: int = mavlink.MAV_MISSION_TYPE_MISSION

    @property
    def command_name(self) -> str:
        return command_name(self.command)


def _item_from_message(msg: MavMessage) -> MissionItem:
    if msg.get_type() == "MISSION_ITEM_INT":
        x, y = int(msg.x), int(msg.y)
    else:  # MISSION_ITEM carries degrees as floats
        x, y = round(msg.x * 1e7), round(msg.y * 1e7)
    return MissionItem(int(msg.seq), int(msg.frame), int(msg.command), int(msg.current), int(msg.autocontinue),
                       float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4),
                       x, y, float(msg.z), int(getattr(msg, "mission_type", 0)))


def _raise_on_mission_ack(msg: MavMessage, during: str) -> None:
    result = int(msg.type)
    entry = mavlink.enums["MAV_MISSION_RESULT"].get(result)
    raise DriverOperationError(
        f"mission download: the autopilot answered {entry.name if entry else result} {during}")


async def download_mission(
    link: MavlinkLink,
    timeout_s: float = 1.5,
    retries: int = 5,
    mission_type: int = mavlink.MAV_MISSION_TYPE_MISSION,
) -> list[MissionItem]:
    """Fetch the mission: MISSION_REQUEST_LIST → MISSION_COUNT, then MISSION_REQUEST_INT →
    MISSION_ITEM_INT for each item, then MISSION_ACK.

    Each request is resent after ``timeout_s`` without an answer, ``retries``
    times; then :class:`DriverTimeoutError`. An error MISSION_ACK from the
    autopilot raises :class:`DriverOperationError`. In ArduPilot, item 0 is home.
    """
    mav, ts, tc = link.mav, link.target_system, link.target_component

    async def exchange(request: MavMessage, accept: Callable[[MavMessage], bool], what: str) -> MavMessage:
        with link.queue("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_ACK") as replies:
            for attempt in range(retries + 1):
                link.send(request)
                deadline = asyncio.get_running_loop().time() + timeout_s
                while (remaining := deadline - asyncio.get_running_loop().time()) > 0.0:
                    try:
                        msg, _ = await replies.get(remaining)
                    except TimeoutError:
                        break
                    if getattr(msg, "mission_type", mission_type) != mission_type:
                        continue
                    if msg.get_type() == "MISSION_ACK":
                        if msg.type != mavlink.MAV_MISSION_ACCEPTED:
                            _raise_on_mission_ack(msg, f"while waiting for {what}")
                        continue
                    if accept(msg):
                        return msg
                log.debug("mission download: no %s (try %d of %d)", what, attempt + 1, retries + 1)
        link.send(mav.mission_ack_encode(ts, tc, mavlink.MAV_MISSION_OPERATION_CANCELLED, mission_type))
        raise DriverTimeoutError(
            f"mission download: no {what} from system {ts} after {retries + 1} tries of {timeout_s:g} s")

    count_msg = await exchange(mav.mission_request_list_encode(ts, tc, mission_type),
                               lambda m: m.get_type() == "MISSION_COUNT", "MISSION_COUNT")
    count = int(count_msg.count)
    items: list[MissionItem] = []
    for seq in range(count):

        def is_item(msg: MavMessage, seq: int = seq) -> bool:
            return msg.get_type() in ("MISSION_ITEM_INT", "MISSION_ITEM") and int(msg.seq) == seq

        item_msg = await exchange(mav.mission_request_int_encode(ts, tc, seq, mission_type), is_item,
                                  f"MISSION_ITEM_INT {seq}")
        items.append(_item_from_message(item_msg))
    link.send(mav.mission_ack_encode(ts, tc, mavlink.MAV_MISSION_ACCEPTED, mission_type))
    log.info("mission download: %d items", count)
    return items


async def read_origin(link: MavlinkLink, timeout_s: float = 1.0, retries: int = 3) -> GeoOrigin:
    """The vehicle's local origin: GPS_GLOBAL_ORIGIN, falling back to HOME_POSITION.

    Each is asked for with MAV_CMD_REQUEST_MESSAGE; raises :class:`DriverTimeoutError`
    or :class:`DriverOperationError` when neither comes.
    """
    failures: list[str] = []
    for msg_type, msg_id in (("GPS_GLOBAL_ORIGIN", mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN),
                             ("HOME_POSITION", mavlink.MAVLINK_MSG_ID_HOME_POSITION)):
        with link.queue(msg_type) as replies:
            try:
                result = await link.command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, (msg_id,),
                                                 timeout_s=timeout_s, retries=retries)
            except DriverTimeoutError as exc:
                failures.append(str(exc))
                continue
            if result != mavlink.MAV_RESULT_ACCEPTED:
                failures.append(f"{msg_type} request: {result_name(result)}")
                continue
            try:
                msg, _ = await replies.get(timeout_s)
            except TimeoutError:
                failures.append(f"{msg_type} accepted but not sent within {timeout_s:g} s")
                continue
        return GeoOrigin(int(msg.latitude), int(msg.longitude), int(msg.altitude), msg_type)
    raise DriverOperationError("cannot read the vehicle's origin: " + "; ".join(failures))


async def mission_to_local_polyline(
    link: MavlinkLink, items: Sequence[MissionItem], *, timeout_s: float = 1.0, retries: int = 3,
) -> list[tuple[float, float]]:
    """The mission's NAV_WAYPOINT items as ``(x_m, y_m)`` north/east about the vehicle's
    origin, which is read from it (:func:`read_origin`); see :func:`waypoints_to_local`."""
    origin = await read_origin(link, timeout_s=timeout_s, retries=retries)
    log.info("mission: origin %.7f, %.7f from %s", origin.lat_deg, origin.lon_deg, origin.source)
    return waypoints_to_local(items, origin)


def waypoints_to_local(
    items: Sequence[MissionItem], origin: GeoOrigin, *, skip_home: bool = True,
) -> list[tuple[float, float]]:
    """The NAV_WAYPOINT items as ``(x_m, y_m)`` north/east about ``origin`` (flat earth).

    Skipped, with a log line per kind: the home item (seq 0 in ArduPilot), items
    that are not NAV_WAYPOINT (a warning for NAV commands with a location, which
    change the path), waypoints in non-global frames, and waypoints at 0,0.
    """
    polyline: list[tuple[float, float]] = []
    skipped: dict[str, int] = {}
    path_changing: set[str] = set()
    for item in items:
        if skip_home and item.seq == 0:
            skipped["home position (seq 0)"] = skipped.get("home position (seq 0)", 0) + 1
            continue
        if item.command != mavlink.MAV_CMD_NAV_WAYPOINT:
            kind = item.command_name
            skipped[kind] = skipped.get(kind, 0) + 1
            if item.command in _NAV_WITH_LOCATION:
                path_changing.add(kind)
            continue
        if item.frame not in _GLOBAL_FRAMES:
            entry = mavlink.enums["MAV_FRAME"].get(item.frame)
            kind = f"NAV_WAYPOINT in frame {entry.name if entry else item.frame}"
            skipped[kind] = skipped.get(kind, 0) + 1
            path_changing.add(kind)
            continue
        if item.x == 0 and item.y == 0:
            kind = "NAV_WAYPOINT at latitude 0, longitude 0"
            skipped[kind] = skipped.get(kind, 0) + 1
            path_changing.add(kind)
            continue
        polyline.append(global_to_local_ne(origin, item.x, item.y))
    for kind, count in skipped.items():
        level = logging.WARNING if kind in path_changing else logging.INFO
        log.log(level, "mission: skipped %d item(s): %s", count, kind)
    return polyline


__all__ = [
    "EKF_BAD_FLAGS",
    "EKF_REQUIRED_FLAGS",
    "MODE_AUTO",
    "MODE_GUIDED",
    "MODE_HOLD",
    "MODE_MANUAL",
    "TYPE_MASK_SPEED_AND_YAW_RATE",
    "AutopilotMonitor",
    "AutopilotPose",
    "GeoOrigin",
    "GuidedVelocity",
    "MissionItem",
    "download_mission",
    "ekf_ready",
    "global_to_local_ne",
    "mission_to_local_polyline",
    "mode_name",
    "read_origin",
    "waypoints_to_local",
]
