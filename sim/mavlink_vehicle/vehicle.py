"""A simulated ArduPilot-Rover-like vehicle on MAVLink, with the diff-drive plant behind it.

It behaves as ArduPilot Rover does where the daemon can tell (the numbers and
rules come from Rover's and GCS_MAVLink's sources):

- HEARTBEAT at 1 Hz with Rover's custom mode and MAV_MODE_FLAG_SAFETY_ARMED;
  modes by MAV_CMD_DO_SET_MODE (param1 with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
  param2 the custom mode: 0 MANUAL, 4 HOLD, 10 AUTO, 15 GUIDED; GUIDED and AUTO
  need a position estimate); arming by MAV_CMD_COMPONENT_ARM_DISARM, refused
  until the start-up delay has passed (the EKF "converging"); every command is
  answered with a COMMAND_ACK addressed to the sender.
- Streams (HEARTBEAT, SYS_STATUS, ATTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT,
  EKF_STATUS_REPORT) at 1 Hz by default; MAV_CMD_SET_MESSAGE_INTERVAL changes
  one, and an interval shorter than 1/(0.8 x SCHED_LOOP_RATE) (whole ms, as
  ArduPilot counts) is refused with MAV_RESULT_DENIED and a STATUSTEXT.
  LOCAL_POSITION_NED and GLOBAL_POSITION_INT are not sent before the EKF has a
  position; messages go out from the main loop, which runs at SCHED_LOOP_RATE.
- SYS_STATUS carries MAV_SYS_STATUS_PREARM_CHECK (healthy once ready, or armed);
  EKF_STATUS_REPORT's flags show attitude only until ready, then a full solution.
- SET_POSITION_TARGET_LOCAL_NED as Rover reads it: ignored unless GUIDED with an
  EKF origin, frames LOCAL_NED, LOCAL_OFFSET_NED, BODY_NED, BODY_OFFSET_NED; the
  position, velocity and acceleration groups count as ignored when *any* of their
  x/y ignore bits is set; a target whose acceleration is not ignored is refused
  with "Ignoring SET_POSITION_TARGET_LOCAL_NED; set ACC_IGNORE in mask". The
  velocity + yaw-rate form drives at ``sign(vx) * |(vx, vy)|`` capped by WP_SPEED,
  turning at the yaw rate (capped like ATC_STR_RAT_MAX); the yaw-rate-only form
  turns on the spot. Position and heading targets are not simulated (ignored).
  Without a new target for GUID_TIMEOUT (3 s) the rover stops and says
  "target not received last 3.0 secs, stopping". Disarmed, it does not move.
- MAVLink 2 signing as ArduPilot does it on serial1 and up: SETUP_SIGNING (refused when armed,
  a zero key turns it off) or ``signing_key`` in the options; then every frame out is signed and
  unsigned, wrongly signed or replayed frames are dropped without an answer (``refused``).
- Missions both ways (item 0 is home, as in ArduPilot; :mod:`sim.mavlink_vehicle.missions`): download by
  MISSION_REQUEST_LIST / MISSION_REQUEST_INT (or MISSION_REQUEST), upload by
  MISSION_COUNT answered with MISSION_REQUEST, re-requested after 1 s, cancelled
  after 8 s of silence; GPS_GLOBAL_ORIGIN and HOME_POSITION on
  MAV_CMD_REQUEST_MESSAGE, SET_GPS_GLOBAL_ORIGIN and MAV_CMD_DO_SET_HOME.
- Faults to inject: link loss (silent and deaf), reboot (time_boot_ms restarts,
  mode, arming, streams and EKF reset; the new EKF origin is where the rover is),
  a pilot switching to HOLD or MANUAL or disarming, the pose streams stopping,
  and dropping the next N incoming messages of a type.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections import Counter
from collections.abc import Sequence
from types import TracebackType
from typing import Any, Self

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drivers.mavlink.signing import Signer, SigningKey
from service.tracking.kinematics import wheel_speeds_from_twist
from service.tracking.types import Pose2D, wrap_angle_rad
from sim.mavlink_vehicle.endpoint import VehicleEndpoint
from sim.mavlink_vehicle.missions import MissionServer, StoredItem
from sim.mavlink_vehicle.options import (
    MODE_AUTO,
    MODE_GUIDED,
    MODE_HOLD,
    MODE_MANUAL,
    MODE_NAMES,
    MODES_NEEDING_POSITION,
    VehicleSimOptions,
    ne_between_e7,
    offset_location_e7,
)
from sim.plant import DiffDrivePlant

log = logging.getLogger(__name__)

# Rover's own masks (Rover/defines.h): x/y only, and a group counts as ignored if any bit is set.
_POS_IGNORE = 0b11
_VEL_IGNORE = 0b11 << 3
_ACC_IGNORE = 0b11 << 6
_YAW_IGNORE = 1 << 10
_YAW_RATE_IGNORE = 1 << 11
_TARGET_FRAMES = (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_OFFSET_NED,
                  mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED)

_STREAMED = (
    mavlink.MAVLINK_MSG_ID_HEARTBEAT,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS,
    mavlink.MAVLINK_MSG_ID_ATTITUDE,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT,
)
_POSE_STREAMS = (mavlink.MAVLINK_MSG_ID_ATTITUDE, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                 mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)
_NEEDS_POSITION = (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)

_EKF_STARTING = mavlink.EKF_ATTITUDE | mavlink.EKF_CONST_POS_MODE
_EKF_GOOD = (mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_HORIZ | mavlink.EKF_VELOCITY_VERT
             | mavlink.EKF_POS_HORIZ_REL | mavlink.EKF_POS_HORIZ_ABS | mavlink.EKF_POS_VERT_ABS
             | mavlink.EKF_PRED_POS_HORIZ_REL | mavlink.EKF_PRED_POS_HORIZ_ABS)
_SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_GPS
            | mavlink.MAV_SYS_STATUS_AHRS | mavlink.MAV_SYS_STATUS_PREARM_CHECK)

#: ArduPilot's flat-earth scaling (Location::offset): metres per 1e-7 degree of latitude.
_STATUSTEXT_LEN = 50


class SimulatedRover:
    """The vehicle: ``async with SimulatedRover(options) as rover:`` runs it in the background;
    ``await rover.run()`` runs it until cancelled. Its attributes are there to inspect."""

    def __init__(self, options: VehicleSimOptions) -> None:
        self.options = options
        self.plant = DiffDrivePlant(options.plant, options.initial_pose)
        self._mav = mavlink.MAVLink(None, srcSystem=options.system_id, srcComponent=options.component_id)
        # The decoder has no key: signatures are checked by the Signer (as the daemon does).
        self._decoder = mavlink.MAVLink(None)
        self._decoder.robust_parsing = True
        self._signer = (Signer(SigningKey(options.signing_key), self._mav, options.signing_link_id)
                        if options.signing_key is not None else None)
        #: Frames dropped for their signature, by reason (unsigned, bad_signature, replayed, ...).
        self.refused: Counter[str] = Counter()
        self._endpoint = VehicleEndpoint(options.endpoint, self._decoder, self._on_message)
        self._task: asyncio.Task[None] | None = None
        self._start_s = 0.0
        self._boot_s = 0.0
        self.mode = options.initial_mode
        self.armed = False
        self.link_lost = False
        self.pose_streams_on = True
        self.origin_e7: tuple[int, int, int] | None = None  # lat, lon, alt_mm
        self.home_e7: tuple[int, int, int] | None = None
        #: Local NED offset of the current EKF origin from the first one (moves at a reboot).
        self._frame_offset_ne = (0.0, 0.0)
        self._first_boot = True
        self._startup_delay_s = options.startup_delay_s
        self._ready_announced = False
        self._target: tuple[float, float] | None = None
        self._target_s = 0.0
        self._drops: Counter[str] = Counter()
        self._pending_faults = sorted(options.faults, key=lambda f: f.at_s)
        self._fault_ends: list[tuple[float, str]] = []
        self.missions = MissionServer(self._mav, self._send, self._now, lambda: self.home_e7, [
            StoredItem(mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_CMD_NAV_WAYPOINT, w.lat_e7, w.lon_e7, w.alt_m)
            for w in options.mission])
        #: What happened, for tests and logs.
        self.received: Counter[str] = Counter()
        self.sent: Counter[str] = Counter()
        self.statustexts: list[tuple[int, str]] = []
        self.commands: list[tuple[int, int]] = []  # (command, result)
        self._statustext_id = 0
        self._intervals_s: dict[int, float | None] = {}
        self._next_due_s: dict[int, float] = {}

    @property
    def mission(self) -> list[StoredItem]:
        """The stored mission, item 0 (home) first."""
        return self.missions.mission

    @mission.setter
    def mission(self, items: list[StoredItem]) -> None:
        self.missions.mission = items

    # -- Lifecycle

    async def __aenter__(self) -> Self:
        await self.open()
        self._task = asyncio.get_running_loop().create_task(self._main_loop(), name="simulated-rover")
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                        tb: TracebackType | None) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        self.close()

    async def open(self) -> None:
        now = asyncio.get_running_loop().time()
        self._start_s = self._boot_s = now
        self._reset_streams()
        await self._endpoint.open()
        log.info("simulated rover (system %d) on %s", self.options.system_id, self.options.endpoint)

    async def run(self) -> None:
        await self.open()
        try:
            await self._main_loop()
        finally:
            self.close()

    def close(self) -> None:
        self._endpoint.close()

    def local_address(self) -> tuple[str, int]:
        return self._endpoint.local_address()

    # -- State

    def _now(self) -> float:
        return asyncio.get_running_loop().time()

    def time_boot_ms(self) -> int:
        return int((self._now() - self._boot_s) * 1000.0) & 0xFFFFFFFF

    @property
    def ready(self) -> bool:
        """The EKF has a position and pre-arm checks pass."""
        return self._now() - self._boot_s >= self._startup_delay_s

    @property
    def intervals_s(self) -> dict[int, float | None]:
        return dict(self._intervals_s)

    def local_pose(self) -> Pose2D:
        """The pose the EKF reports: the plant's, about the current origin."""
        pose = self.plant.pose
        return Pose2D(pose.x_m - self._frame_offset_ne[0], pose.y_m - self._frame_offset_ne[1], pose.theta_rad)

    def _reset_streams(self) -> None:
        default_s = 1.0 / self.options.default_stream_rate_hz
        self._intervals_s = dict.fromkeys(_STREAMED, default_s)
        self._intervals_s[mavlink.MAVLINK_MSG_ID_HEARTBEAT] = 1.0
        self._next_due_s = dict.fromkeys(_STREAMED, self._boot_s)  # everything once at boot

    # -- Faults and pilot actions

    def pilot_set_mode(self, mode: int) -> None:
        """A pilot's mode switch (no command, no ack)."""
        log.info("simulated rover: pilot sets %s", MODE_NAMES.get(mode, mode))
        self._set_mode(mode)

    def pilot_disarm(self) -> None:
        self.armed = False
        self._target = None

    def set_link_lost(self, lost: bool) -> None:
        self.link_lost = lost
        self._endpoint.deaf = lost
        if lost:
            self._endpoint.drop_clients()

    def set_pose_streams(self, on: bool) -> None:
        self.pose_streams_on = on

    def drop_incoming(self, msg_type: str, count: int = 1) -> None:
        """Lose the next ``count`` received messages of ``msg_type``."""
        self._drops[msg_type] += count

    def reboot(self, startup_delay_s: float | None = None) -> None:
        """Restart: time_boot_ms from 0, mode, arming, streams and EKF reset; the rover stays put.
        ``startup_delay_s`` replaces the options' delay for this boot."""
        log.info("simulated rover: rebooting")
        self._boot_s = self._now()
        if startup_delay_s is not None:
            self._startup_delay_s = startup_delay_s
        self.mode = self.options.initial_mode
        self.armed = False
        self._target = None
        self.missions.reset()
        self.origin_e7 = None
        self.home_e7 = None
        self._ready_announced = False
        self._reset_streams()
        self.plant.set_command(wheel_speeds_from_twist(0.0, 0.0, self.options.plant.wheel_radius_m,
                                                       self.options.plant.track_width_m))

    def set_origin(self, lat_e7: int, lon_e7: int, alt_mm: int) -> None:
        """Set the EKF origin; local positions are reported about it from now on."""
        self.origin_e7 = (lat_e7, lon_e7, alt_mm)
        first_lat_e7, first_lon_e7 = self.options.origin_e7
        self._frame_offset_ne = ne_between_e7(first_lat_e7, first_lon_e7, lat_e7, lon_e7)
        self._send(self._origin_message())

    def set_home(self, lat_e7: int, lon_e7: int, alt_mm: int) -> None:
        self.home_e7 = (lat_e7, lon_e7, alt_mm)
        self._send(self._home_message())

    def statustext(self, severity: int, text: str) -> None:
        """Send a STATUSTEXT; a text longer than one message goes in chunks, as MAVLink 2 allows."""
        self.statustexts.append((severity, text))
        data = text.encode()
        if len(data) <= _STATUSTEXT_LEN:
            self._send(self._mav.statustext_encode(severity, data))
            return
        self._statustext_id = self._statustext_id % 65535 + 1
        chunks = [data[i:i + _STATUSTEXT_LEN] for i in range(0, len(data), _STATUSTEXT_LEN)]
        if len(chunks[-1]) == _STATUSTEXT_LEN:
            chunks.append(b"")  # the end of a long text is a chunk that holds a NUL
        for seq, chunk in enumerate(chunks):
            self._send(self._mav.statustext_encode(severity, chunk, self._statustext_id, seq))

    # -- The main loop

    async def _main_loop(self) -> None:
        loop = asyncio.get_running_loop()
        period_s = 1.0 / self.options.sched_loop_rate_hz
        deadline = last = loop.time()
        while True:
            deadline += period_s
            await asyncio.sleep(max(0.0, deadline - loop.time()))
            now = loop.time()
            if now - deadline > 10 * period_s:
                deadline = now
            dt_s, last = now - last, now
            self._apply_faults(now)
            self._update(now, dt_s)
            self._send_due(now)

    def _apply_faults(self, now: float) -> None:
        elapsed = now - self._start_s
        while self._pending_faults and self._pending_faults[0].at_s <= elapsed:
            fault = self._pending_faults.pop(0)
            log.info("simulated rover: fault %s at %.1f s", fault.kind, elapsed)
            if fault.kind == "hold":
                self.pilot_set_mode(MODE_HOLD)
            elif fault.kind == "manual":
                self.pilot_set_mode(MODE_MANUAL)
            elif fault.kind == "disarm":
                self.pilot_disarm()
            elif fault.kind == "reboot":
                self.reboot()
            elif fault.kind == "linkloss":
                self.set_link_lost(True)
            elif fault.kind == "posestop":
                self.set_pose_streams(False)
            if fault.duration_s is not None and fault.kind in ("linkloss", "posestop"):
                self._fault_ends.append((fault.at_s + fault.duration_s, fault.kind))
        for end in [e for e in self._fault_ends if e[0] <= elapsed]:
            self._fault_ends.remove(end)
            log.info("simulated rover: fault %s ends", end[1])
            if end[1] == "linkloss":
                self.set_link_lost(False)
            else:
                self.set_pose_streams(True)

    def _update(self, now: float, dt_s: float) -> None:
        if self.ready and not self._ready_announced:
            self._become_ready()
        if self._target is not None and now - self._target_s > self.options.guided_timeout_s:
            self._target = None
            self.statustext(mavlink.MAV_SEVERITY_WARNING,
                            f"target not received last {self.options.guided_timeout_s:.1f} secs, stopping")
        v_mps = w_radps = 0.0
        if self.armed and self.mode == MODE_GUIDED and self._target is not None:
            v_mps, w_radps = self._target
        params = self.options.plant
        self.plant.set_command(wheel_speeds_from_twist(v_mps, w_radps, params.wheel_radius_m,
                                                       params.track_width_m))
        if dt_s > 0.0:
            self.plant.step(dt_s)
        self.missions.maybe_tick(now)

    def _become_ready(self) -> None:
        self._ready_announced = True
        alt_mm = round(self.options.origin_alt_m * 1000.0)
        if self.origin_e7 is None:
            if self._first_boot:
                lat_e7, lon_e7 = self.options.origin_e7
            else:
                # A fresh EKF takes its origin where the rover is now.
                lat_e7, lon_e7 = self._global_of(self.plant.pose.x_m, self.plant.pose.y_m)
            self.statustext(mavlink.MAV_SEVERITY_INFO, "EKF3 IMU0 origin set")
            self.set_origin(lat_e7, lon_e7, alt_mm)
        self._first_boot = False
        pose = self.plant.pose
        home_lat_e7, home_lon_e7 = self._global_of(pose.x_m, pose.y_m)
        self.set_home(home_lat_e7, home_lon_e7, alt_mm)

    def _global_of(self, x_m: float, y_m: float) -> tuple[int, int]:
        """Latitude/longitude (degE7) of a plant position (north/east of the first origin)."""
        lat_e7, lon_e7 = self.options.origin_e7
        return offset_location_e7(lat_e7, lon_e7, x_m, y_m)

    # -- Sending

    def _send(self, msg: Any) -> None:
        if self.link_lost:
            return
        if self._signer is not None:
            self._signer.before_send()
        data = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        self.sent[msg.get_type()] += 1
        self._endpoint.send(data)

    def _send_due(self, now: float) -> None:
        time_boot_ms = int((now - self._boot_s) * 1000.0) & 0xFFFFFFFF  # one stamp for the whole loop
        for msg_id, interval_s in self._intervals_s.items():
            if interval_s is None:
                continue
            due = self._next_due_s.get(msg_id)
            if due is None:
                # On the boot-time grid, so messages at the same rate go out together.
                due = self._boot_s + math.ceil((now - self._boot_s) / interval_s) * interval_s
                self._next_due_s[msg_id] = due
            if now + 1e-6 < due:
                continue
            due += interval_s
            if due <= now:
                due = now + interval_s
            self._next_due_s[msg_id] = due
            self._send_stream(msg_id, time_boot_ms)

    def _send_stream(self, msg_id: int, time_boot_ms: int) -> None:
        if msg_id in _POSE_STREAMS and not self.pose_streams_on:
            return
        if msg_id in _NEEDS_POSITION and not (self.ready and self.origin_e7 is not None):
            return
        msg = self._stream_message(msg_id, time_boot_ms)
        if msg is not None:
            self._send(msg)

    def _stream_message(self, msg_id: int, time_boot_ms: int) -> Any:
        mav = self._mav
        pose = self.local_pose()
        twist = self.plant.ground_twist
        yaw = wrap_angle_rad(pose.theta_rad)
        vx, vy = twist.v_mps * math.cos(yaw), twist.v_mps * math.sin(yaw)
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return self._heartbeat()
        if msg_id == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            health = _SENSORS & ~(mavlink.MAV_SYS_STATUS_PREARM_CHECK | mavlink.MAV_SYS_STATUS_AHRS)
            if self.ready:
                health |= mavlink.MAV_SYS_STATUS_AHRS
            if self.ready or self.armed:
                health |= mavlink.MAV_SYS_STATUS_PREARM_CHECK
            return mav.sys_status_encode(_SENSORS, _SENSORS, health, 100, 12600, -1, -1, 0, 0, 0, 0, 0, 0)
        if msg_id == mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT:
            good = self.ready
            variance = 0.05 if good else 1.0
            return mav.ekf_status_report_encode(_EKF_GOOD if good else _EKF_STARTING,
                                                variance, variance, variance, variance, 0.0)
        if msg_id == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            return mav.attitude_encode(time_boot_ms, 0.0, 0.0, yaw, 0.0, 0.0, twist.w_radps)
        if msg_id == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return mav.local_position_ned_encode(time_boot_ms, pose.x_m, pose.y_m, 0.0, vx, vy, 0.0)
        if msg_id == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            assert self.origin_e7 is not None
            lat_e7, lon_e7 = self._global_of(self.plant.pose.x_m, self.plant.pose.y_m)
            heading_cdeg = round(math.degrees(yaw) * 100.0) % 36000
            return mav.global_position_int_encode(time_boot_ms, lat_e7, lon_e7, self.origin_e7[2], 0,
                                                  round(vx * 100), round(vy * 100), 0, heading_cdeg)
        return None

    def _heartbeat(self) -> Any:
        base_mode = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.mode == MODE_MANUAL:
            base_mode |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        if self.mode in (MODE_GUIDED, MODE_AUTO):
            base_mode |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            base_mode |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        status = mavlink.MAV_STATE_STANDBY if self.mode == MODE_HOLD else mavlink.MAV_STATE_ACTIVE
        return self._mav.heartbeat_encode(mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                          base_mode, self.mode, status)

    def _origin_message(self) -> Any:
        assert self.origin_e7 is not None
        lat_e7, lon_e7, alt_mm = self.origin_e7
        return self._mav.gps_global_origin_encode(lat_e7, lon_e7, alt_mm, 0)

    def _home_message(self) -> Any:
        assert self.home_e7 is not None
        lat_e7, lon_e7, alt_mm = self.home_e7
        north_m = east_m = 0.0
        if self.origin_e7 is not None:
            north_m, east_m = ne_between_e7(self.origin_e7[0], self.origin_e7[1], lat_e7, lon_e7)
        return self._mav.home_position_encode(lat_e7, lon_e7, alt_mm, north_m, east_m, 0.0,
                                              [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0)

    # -- Receiving

    def _on_message(self, msg: Any, peer: Any) -> None:
        if self._signer is not None:
            rejection = self._signer.check(msg.get_msgbuf())
            if rejection is not None:
                self.refused[rejection] += 1
                return
        try:
            self._handle(msg)
        except Exception:  # the simulator must not die of a message it does not like
            log.exception("simulated rover: handling %s failed", msg.get_type())

    @property
    def rx_bad(self) -> int:
        """Frames that failed to decode (bad CRC, malformed, truncated, unknown message id)."""
        return self._endpoint.rx_bad

    def _for_us(self, msg: Any) -> bool:
        target = getattr(msg, "target_system", 0)
        return bool(target in (0, self.options.system_id))

    def _handle(self, msg: Any) -> None:
        msg_type = msg.get_type()
        own = (msg.get_srcSystem(), msg.get_srcComponent()) == (self.options.system_id, self.options.component_id)
        if own or not self._for_us(msg):
            return
        if self._drops[msg_type] > 0:
            self._drops[msg_type] -= 1
            log.info("simulated rover: dropping %s (injected)", msg_type)
            return
        self.received[msg_type] += 1
        handler = {
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_position_target,
            "SET_GPS_GLOBAL_ORIGIN": self._on_set_origin,
            "SETUP_SIGNING": self._on_setup_signing,
            **self.missions.handlers(),
        }.get(msg_type)
        if handler is not None:
            handler(msg)

    # -- Commands

    def _ack(self, msg: Any, command: int, result: int) -> None:
        self.commands.append((command, result))
        self._send(self._mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(),
                                                msg.get_srcComponent()))

    def _on_command_long(self, msg: Any) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._ack(msg, msg.command, self._command(msg.command, params))

    def _on_command_int(self, msg: Any) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x * 1e-7, msg.y * 1e-7, msg.z)
        self._ack(msg, msg.command, self._command(msg.command, params))

    def _command(self, command: int, p: Sequence[float]) -> int:
        if command == mavlink.MAV_CMD_DO_SET_MODE:
            if not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return int(mavlink.MAV_RESULT_UNSUPPORTED)
            return self._command_set_mode(int(p[1]))
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            return self._command_arm(p[0] == 1.0, int(p[1]) == 21196)
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._command_message_interval(int(p[0]), int(p[1]), p[2])
        if command == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            interval = self._intervals_s.get(int(p[0]))
            self._send(self._mav.message_interval_encode(int(p[0]), -1 if interval is None
                                                         else round(interval * 1e6)))
            return int(mavlink.MAV_RESULT_ACCEPTED)
        if command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            return self._command_request_message(int(p[0]))
        if command == mavlink.MAV_CMD_GET_HOME_POSITION:
            return self._command_request_message(mavlink.MAVLINK_MSG_ID_HOME_POSITION)
        if command == mavlink.MAV_CMD_DO_SET_HOME:
            return self._command_set_home(p)
        return int(mavlink.MAV_RESULT_UNSUPPORTED)

    def _set_mode(self, mode: int) -> None:
        if mode != self.mode:
            self._target = None
        self.mode = mode

    def _command_set_mode(self, mode: int) -> int:
        if mode not in MODE_NAMES:
            return int(mavlink.MAV_RESULT_FAILED)
        if mode in MODES_NEEDING_POSITION and not (self.ready and self.origin_e7 is not None):
            self.statustext(mavlink.MAV_SEVERITY_WARNING,
                            f"Mode change to {MODE_NAMES[mode]} failed: requires position")
            return int(mavlink.MAV_RESULT_FAILED)
        self._set_mode(mode)
        return int(mavlink.MAV_RESULT_ACCEPTED)

    def _command_arm(self, arm: bool, force: bool) -> int:
        if not arm:
            self.armed = False
            self._target = None
            self.statustext(mavlink.MAV_SEVERITY_INFO, "Disarming motors")
            return int(mavlink.MAV_RESULT_ACCEPTED)
        if self.armed:
            return int(mavlink.MAV_RESULT_ACCEPTED)
        if not self.ready and not force:
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "PreArm: EKF3 waiting for GPS config data")
            return int(mavlink.MAV_RESULT_FAILED)
        self.armed = True
        self.statustext(mavlink.MAV_SEVERITY_INFO, "Arming motors")
        return int(mavlink.MAV_RESULT_ACCEPTED)

    def _command_message_interval(self, msg_id: int, interval_us: int, instance: float) -> int:
        if instance != 0.0:
            return int(mavlink.MAV_RESULT_DENIED)
        if msg_id not in _STREAMED:
            return int(mavlink.MAV_RESULT_FAILED)
        interval_s: float | None
        if interval_us == 0:
            interval_s = 1.0 / self.options.default_stream_rate_hz
            if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
                interval_s = 1.0
        elif interval_us == -1:
            interval_s = None
        elif interval_us < -1:
            return int(mavlink.MAV_RESULT_DENIED)
        else:
            interval_ms = 1 if interval_us < 1000 else min(interval_us // 1000, 60000)
            loop_period_us = 1e6 / self.options.sched_loop_rate_hz
            if interval_ms * 800 < loop_period_us and self.options.accept_capped_rates:
                interval_ms = math.ceil(loop_period_us / 800)  # acked, and sent at the cap
            elif interval_ms * 800 < loop_period_us:
                self.statustext(mavlink.MAV_SEVERITY_WARNING,
                                f"Requested rate for message ID {msg_id} too fast. Increase SCHED_LOOP_RATE")
                return int(mavlink.MAV_RESULT_DENIED)
            interval_s = interval_ms / 1000.0
        self._intervals_s[msg_id] = interval_s
        self._next_due_s.pop(msg_id, None)
        return int(mavlink.MAV_RESULT_ACCEPTED)

    def _command_request_message(self, msg_id: int) -> int:
        if msg_id == mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
            if self.origin_e7 is None:
                return int(mavlink.MAV_RESULT_FAILED)
            self._send(self._origin_message())
        elif msg_id == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            if self.home_e7 is None:
                return int(mavlink.MAV_RESULT_FAILED)
            self._send(self._home_message())
        elif msg_id in _STREAMED:
            if msg_id in _NEEDS_POSITION and not (self.ready and self.origin_e7 is not None):
                return int(mavlink.MAV_RESULT_FAILED)
            self._send(self._stream_message(msg_id, self.time_boot_ms()))
        else:
            return int(mavlink.MAV_RESULT_UNSUPPORTED)
        return int(mavlink.MAV_RESULT_ACCEPTED)

    def _command_set_home(self, p: Sequence[float]) -> int:
        if self.origin_e7 is None:
            return int(mavlink.MAV_RESULT_FAILED)
        if p[0] == 1.0:
            lat_e7, lon_e7 = self._global_of(self.plant.pose.x_m, self.plant.pose.y_m)
            self.set_home(lat_e7, lon_e7, self.origin_e7[2])
        else:
            if not (-90.0 <= p[4] <= 90.0 and -180.0 <= p[5] <= 180.0) or (p[4] == 0.0 and p[5] == 0.0):
                return int(mavlink.MAV_RESULT_DENIED)
            self.set_home(round(p[4] * 1e7), round(p[5] * 1e7), round(p[6] * 1000.0))
        return int(mavlink.MAV_RESULT_ACCEPTED)

    def _on_set_origin(self, msg: Any) -> None:
        if self.origin_e7 is not None:
            return  # an EKF origin, once set, stays until reboot
        self.statustext(mavlink.MAV_SEVERITY_INFO, "EKF3 IMU0 origin set")
        self.set_origin(int(msg.latitude), int(msg.longitude), int(msg.altitude))

    def _on_setup_signing(self, msg: Any) -> None:
        """Store a key (ArduPilot: only while disarmed, no ack); a zero key with timestamp 0 turns signing off."""
        if int(getattr(msg, "target_system", 0)) != self.options.system_id:
            return
        if self.armed:
            self.statustext(mavlink.MAV_SEVERITY_ERROR, "ERROR: Won't setup signing when armed")
            return
        secret = bytes(msg.secret_key)
        if not any(secret) and int(msg.initial_timestamp) == 0:
            self._signer = None
            self._mav.signing.secret_key = None
            self._mav.signing.sign_outgoing = False
            log.info("simulated rover: signing turned off")
            return
        self._signer = Signer(SigningKey(secret), self._mav, self.options.signing_link_id)
        self._mav.signing.timestamp = max(self._mav.signing.timestamp, int(msg.initial_timestamp))
        log.info("simulated rover: signing key stored (%s)", self._signer.key)

    # -- Guided targets

    def _on_position_target(self, msg: Any) -> None:
        if self.mode != MODE_GUIDED or self.origin_e7 is None:
            return
        if msg.coordinate_frame not in _TARGET_FRAMES:
            return
        mask = int(msg.type_mask)
        pos_ignore = bool(mask & _POS_IGNORE)
        vel_ignore = bool(mask & _VEL_IGNORE)
        acc_ignore = bool(mask & _ACC_IGNORE)
        yaw_ignore = bool(mask & _YAW_IGNORE)
        yaw_rate_ignore = bool(mask & _YAW_RATE_IGNORE)
        speed = 0.0
        if not vel_ignore:
            speed = min(math.hypot(msg.vx, msg.vy), self.options.wp_speed_mps)
            if (not yaw_ignore or not yaw_rate_ignore) and msg.vx < 0.0:
                speed = -speed
        if not acc_ignore:
            self.statustext(mavlink.MAV_SEVERITY_INFO,
                            "Ignoring SET_POSITION_TARGET_LOCAL_NED; set ACC_IGNORE in mask")
            return
        if not pos_ignore:
            log.debug("simulated rover: position targets are not simulated")
            return
        limit = self.options.max_turn_rate_radps
        turn_rate = max(-limit, min(limit, float(msg.yaw_rate))) if math.isfinite(msg.yaw_rate) else 0.0
        if not math.isfinite(speed):
            return
        if not vel_ignore and yaw_ignore and not yaw_rate_ignore:
            self._set_target(speed, turn_rate)
        elif vel_ignore and yaw_ignore and not yaw_rate_ignore:
            self._set_target(0.0, turn_rate)
        else:
            log.debug("simulated rover: heading targets are not simulated (type_mask 0x%x)", mask)

    def _set_target(self, v_mps: float, w_radps: float) -> None:
        self._target = (v_mps, w_radps)
        self._target_s = self._now()

