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
- Missions both ways (item 0 is home, as in ArduPilot): download by
  MISSION_REQUEST_LIST / MISSION_REQUEST_INT (or MISSION_REQUEST), upload by
  MISSION_COUNT answered with MISSION_REQUEST, re-requested after 1 s, cancelled
  after 8 s of silence; GPS_GLOBAL_ORIGIN and HOME_POSITION on
  MAV_CMD_REQUEST_MESSAGE, SET_GPS_GLOBAL_ORIGIN and MAV_CMD_DO_SET_HOME.
- Faults to inject: link loss (silent and deaf), reboot (time_boot_ms restarts,
  mode, arming, streams and EKF reset; the new EKF origin is where the rover is),
  a pilot switching to HOLD or MANUAL or disarming, the pose streams stopping,
  and dropping the next N incoming messages of a type.

Endpoints: ``udpin:HOST:PORT`` (listen, answer the last sender),
``udpout:HOST:PORT``, ``tcpin:HOST:PORT`` (a server, like SITL's 5760; ``tcp:``
means the same here). Run it on its own with ``neurotrack sim --mavlink ENDPOINT``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import math
import re
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import yaml
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from service.tracking.kinematics import wheel_speeds_from_twist
from service.tracking.types import Pose2D, wrap_angle_rad
from sim.plant import DiffDrivePlant, PlantParams

log = logging.getLogger(__name__)

MODE_MANUAL = 0
MODE_HOLD = 4
MODE_AUTO = 10
MODE_GUIDED = 15
_MODES = {0: "MANUAL", 4: "HOLD", 10: "AUTO", 15: "GUIDED"}
_MODES_NEEDING_POSITION = {MODE_AUTO, MODE_GUIDED}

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
_LOCATION_SCALING_FACTOR_M = 0.011131884502145034
_UPLOAD_REREQUEST_S = 1.0
_UPLOAD_TIMEOUT_S = 8.0
_STATUSTEXT_LEN = 50


def offset_location_e7(lat_e7: int, lon_e7: int, north_m: float, east_m: float) -> tuple[int, int]:
    """The point ``north_m``/``east_m`` from ``lat_e7``/``lon_e7`` (ArduPilot's Location::offset)."""
    dlat_e7 = north_m / _LOCATION_SCALING_FACTOR_M
    mid_lat_rad = math.radians((lat_e7 + 0.5 * dlat_e7) * 1e-7)
    dlon_e7 = east_m / _LOCATION_SCALING_FACTOR_M / max(math.cos(mid_lat_rad), 0.01)
    return round(lat_e7 + dlat_e7), round(lon_e7 + dlon_e7)


def _ne_between_e7(from_lat_e7: int, from_lon_e7: int, to_lat_e7: int, to_lon_e7: int) -> tuple[float, float]:
    north_m = (to_lat_e7 - from_lat_e7) * _LOCATION_SCALING_FACTOR_M
    mid_lat_rad = math.radians(0.5 * (to_lat_e7 + from_lat_e7) * 1e-7)
    east_m = (to_lon_e7 - from_lon_e7) * _LOCATION_SCALING_FACTOR_M * max(math.cos(mid_lat_rad), 0.01)
    return north_m, east_m


# --- Options -------------------------------------------------------------------------------

FAULT_KINDS = ("hold", "manual", "disarm", "linkloss", "reboot", "posestop")


@dataclass(frozen=True, slots=True)
class FaultSpec:
    """A fault at ``at_s`` seconds after the simulator starts; ``duration_s`` for the
    ones that end (link loss, pose streams stopped), None for "until the end"."""

    kind: str
    at_s: float
    duration_s: float | None = None

    @classmethod
    def parse(cls, text: str) -> FaultSpec:
        """``KIND@SECONDS[:DURATION]``, e.g. ``hold@12``, ``linkloss@10:5``."""
        match = re.fullmatch(r"(?P<kind>[a-z]+)@(?P<at>[0-9.]+)(?::(?P<dur>[0-9.]+))?", text.strip())
        if match is None or match["kind"] not in FAULT_KINDS:
            raise ValueError(f"fault {text!r}: expected KIND@SECONDS[:DURATION] with KIND one of "
                             f"{', '.join(FAULT_KINDS)}")
        try:
            at_s = float(match["at"])
            duration_s = float(match["dur"]) if match["dur"] else None
        except ValueError:
            raise ValueError(f"fault {text!r}: times must be numbers of seconds") from None
        return cls(match["kind"], at_s, duration_s)


@dataclass(frozen=True, slots=True)
class MissionWaypoint:
    lat_e7: int
    lon_e7: int
    alt_m: float = 0.0


@dataclass(frozen=True, slots=True)
class VehicleSimOptions:
    endpoint: str = "tcpin:127.0.0.1:5760"
    system_id: int = 1
    component_id: int = 1
    #: Seconds from boot until the EKF has a position and pre-arm checks pass.
    startup_delay_s: float = 5.0
    #: WP_SPEED: the guided speed cap.
    wp_speed_mps: float = 2.0
    #: Turn rate cap, like ATC_STR_RAT_MAX (120 deg/s).
    max_turn_rate_radps: float = math.radians(120.0)
    #: SCHED_LOOP_RATE: the main loop rate; streams are capped at 0.8 x this.
    sched_loop_rate_hz: float = 50.0
    #: GUID_TIMEOUT: stop when no target came for this long.
    guided_timeout_s: float = 3.0
    #: Rate of every stream until SET_MESSAGE_INTERVAL changes it (ArduPilot: 1 Hz).
    default_stream_rate_hz: float = 1.0
    plant: PlantParams = field(default_factory=PlantParams)
    #: The rover's start in local NED about the origin.
    initial_pose: Pose2D = field(default_factory=lambda: Pose2D(0.0, 0.0, 0.0))
    #: The EKF origin at first boot (ArduPilot SITL's default location).
    origin_lat_deg: float = -35.363261
    origin_lon_deg: float = 149.165230
    origin_alt_m: float = 584.0
    #: The mission it boots with (item 0, home, is added).
    mission: tuple[MissionWaypoint, ...] = ()
    faults: tuple[FaultSpec, ...] = ()
    initial_mode: int = MODE_MANUAL

    def __post_init__(self) -> None:
        checks = (("startup_delay_s", self.startup_delay_s >= 0.0),
                  ("wp_speed_mps", self.wp_speed_mps > 0.0),
                  ("max_turn_rate_radps", self.max_turn_rate_radps > 0.0),
                  ("sched_loop_rate_hz", self.sched_loop_rate_hz > 0.0),
                  ("guided_timeout_s", self.guided_timeout_s > 0.0),
                  ("default_stream_rate_hz", self.default_stream_rate_hz > 0.0),
                  ("system_id", 1 <= self.system_id <= 255),
                  ("component_id", 1 <= self.component_id <= 255),
                  ("initial_mode", self.initial_mode in _MODES))
        for name, ok in checks:
            if not ok:
                raise ValueError(f"VehicleSimOptions: {name}={getattr(self, name)!r} is out of range")
        _parse_endpoint(self.endpoint)

    @property
    def origin_e7(self) -> tuple[int, int]:
        return round(self.origin_lat_deg * 1e7), round(self.origin_lon_deg * 1e7)


def load_mission_file(path: Path, origin_lat_deg: float, origin_lon_deg: float) -> tuple[MissionWaypoint, ...]:
    """Read a YAML mission: a list (or ``{waypoints: [...]}``) whose entries are either
    ``{lat_deg, lon_deg[, alt_m]}`` or ``{x_m, y_m[, alt_m]}`` (north/east metres about the origin)."""
    try:
        document = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as exc:
        raise ValueError(f"mission file {path}: {exc}") from exc
    entries = document.get("waypoints") if isinstance(document, dict) else document
    if not isinstance(entries, list):
        raise ValueError(f"mission file {path}: expected a list of waypoints (or a 'waypoints' list)")
    origin_lat_e7, origin_lon_e7 = round(origin_lat_deg * 1e7), round(origin_lon_deg * 1e7)
    waypoints: list[MissionWaypoint] = []
    for index, entry in enumerate(entries):
        where = f"mission file {path}: waypoint {index}"
        if not isinstance(entry, dict):
            raise ValueError(f"{where}: expected a mapping, got {entry!r}")
        try:
            alt_m = float(entry.get("alt_m", 0.0))
            if "lat_deg" in entry or "lon_deg" in entry:
                lat_e7, lon_e7 = round(float(entry["lat_deg"]) * 1e7), round(float(entry["lon_deg"]) * 1e7)
            elif "x_m" in entry or "y_m" in entry:
                lat_e7, lon_e7 = offset_location_e7(origin_lat_e7, origin_lon_e7,
                                                    float(entry["x_m"]), float(entry["y_m"]))
            else:
                raise ValueError("needs lat_deg/lon_deg or x_m/y_m")
        except KeyError as exc:
            raise ValueError(f"{where}: missing {exc.args[0]}") from None
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{where}: {exc}") from None
        if not (-900_000_000 <= lat_e7 <= 900_000_000 and -1_800_000_000 <= lon_e7 <= 1_800_000_000):
            raise ValueError(f"{where}: latitude/longitude out of range")
        waypoints.append(MissionWaypoint(lat_e7, lon_e7, alt_m))
    return tuple(waypoints)


# --- Transports ----------------------------------------------------------------------------

_ByteSink = Callable[[bytes, Any, bool], None]  # (data, peer key, end of datagram)
_ENDPOINT = re.compile(r"(?P<kind>udpin|udpout|tcpin|tcp):(?P<host>[^:\s]+):(?P<port>\d{1,5})")


class _DatagramFace(asyncio.DatagramProtocol):
    def __init__(self, sink: _ByteSink, remember: Callable[[Any], None]) -> None:
        self._sink = sink
        self._remember = remember

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self._remember(addr)
        self._sink(data, addr, True)

    def error_received(self, exc: Exception) -> None:
        log.debug("simulated vehicle: UDP error %s", exc)


class _StreamFace(asyncio.Protocol):
    def __init__(self, server: _Endpoint) -> None:
        self._server = server
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        self._server.clients.add(self)
        log.info("simulated vehicle: TCP client %s connected", transport.get_extra_info("peername"))

    def data_received(self, data: bytes) -> None:
        self._server.sink(data, id(self), False)

    def connection_lost(self, exc: Exception | None) -> None:
        self._server.clients.discard(self)
        self._server.forget(id(self))


def _parse_endpoint(text: str) -> re.Match[str]:
    match = _ENDPOINT.fullmatch(text)
    if match is None or int(match["port"]) > 65535:
        raise ValueError(f"simulated vehicle endpoint {text!r}: expected udpin:HOST:PORT, "
                         "udpout:HOST:PORT or tcpin:HOST:PORT")
    return match


class _Endpoint:
    """udpin / udpout / tcpin, with no dependency on the daemon's drivers."""

    def __init__(self, text: str, sink: _ByteSink, forget: Callable[[Any], None]) -> None:
        match = _parse_endpoint(text)
        self.kind = "tcpin" if match["kind"] == "tcp" else match["kind"]
        self.address = (match["host"], int(match["port"]))
        self.sink = sink
        self.forget = forget
        self.clients: set[_StreamFace] = set()
        self._udp: asyncio.DatagramTransport | None = None
        self._server: asyncio.Server | None = None
        self._peer: Any = None

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            if self.kind == "udpin":
                self._udp, _ = await loop.create_datagram_endpoint(
                    lambda: _DatagramFace(self.sink, self._remember), local_addr=self.address)
            elif self.kind == "udpout":
                self._udp, _ = await loop.create_datagram_endpoint(
                    lambda: _DatagramFace(self.sink, lambda addr: None), remote_addr=self.address)
            else:
                self._server = await loop.create_server(lambda: _StreamFace(self), *self.address)
        except OSError as exc:
            raise OSError(f"simulated vehicle: cannot open {self.kind}:{self.address[0]}:{self.address[1]}: "
                          f"{exc}") from exc

    def _remember(self, addr: Any) -> None:
        self._peer = addr

    def local_address(self) -> tuple[str, int]:
        if self._udp is not None:
            sockname = self._udp.get_extra_info("sockname")
        else:
            assert self._server is not None
            sockname = self._server.sockets[0].getsockname()
        return str(sockname[0]), int(sockname[1])

    def send(self, data: bytes) -> None:
        if self._udp is not None:
            if self.kind == "udpout":
                self._udp.sendto(data)
            elif self._peer is not None:
                self._udp.sendto(data, self._peer)
            return
        for client in list(self.clients):
            if client.transport is not None and not client.transport.is_closing():
                client.transport.write(data)

    def drop_clients(self) -> None:
        for client in list(self.clients):
            if client.transport is not None:
                client.transport.abort()

    def close(self) -> None:
        if self._udp is not None:
            self._udp.close()
        if self._server is not None:
            self._server.close()
        self.drop_clients()


# --- The vehicle ---------------------------------------------------------------------------

@dataclass
class _StoredItem:
    frame: int
    command: int
    x: int
    y: int
    z: float
    params: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    autocontinue: int = 1


@dataclass
class _Upload:
    sysid: int
    compid: int
    count: int
    next_seq: int = 0
    items: list[_StoredItem] = field(default_factory=list)
    last_request_s: float = 0.0
    last_receive_s: float = 0.0


class SimulatedRover:
    """The vehicle: ``async with SimulatedRover(options) as rover:`` runs it in the background;
    ``await rover.run()`` runs it until cancelled. Its attributes are there to inspect."""

    def __init__(self, options: VehicleSimOptions) -> None:
        self.options = options
        self.plant = DiffDrivePlant(options.plant, options.initial_pose)
        self._mav = mavlink.MAVLink(None, srcSystem=options.system_id, srcComponent=options.component_id)
        self._parsers: dict[Any, Any] = {}
        self._endpoint = _Endpoint(options.endpoint, self._on_bytes, self._forget_parser)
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
        self._upload: _Upload | None = None
        self._drops: Counter[str] = Counter()
        self._pending_faults = sorted(options.faults, key=lambda f: f.at_s)
        self._fault_ends: list[tuple[float, str]] = []
        self.mission: list[_StoredItem] = [_StoredItem(mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_NAV_WAYPOINT, 0, 0, 0)]
        self.mission += [_StoredItem(mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_CMD_NAV_WAYPOINT,
                                     w.lat_e7, w.lon_e7, w.alt_m) for w in options.mission]
        #: What happened, for tests and logs.
        self.received: Counter[str] = Counter()
        self.sent: Counter[str] = Counter()
        self.statustexts: list[tuple[int, str]] = []
        self.commands: list[tuple[int, int]] = []  # (command, result)
        self.rx_bad = 0
        self._statustext_id = 0
        self._intervals_s: dict[int, float | None] = {}
        self._next_due_s: dict[int, float] = {}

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
        log.info("simulated rover: pilot sets %s", _MODES.get(mode, mode))
        self._set_mode(mode)

    def pilot_disarm(self) -> None:
        self.armed = False
        self._target = None

    def set_link_lost(self, lost: bool) -> None:
        self.link_lost = lost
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
        self._upload = None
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
        self._frame_offset_ne = _ne_between_e7(first_lat_e7, first_lon_e7, lat_e7, lon_e7)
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
        if self._upload is not None:
            self._upload_tick(now)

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
            north_m, east_m = _ne_between_e7(self.origin_e7[0], self.origin_e7[1], lat_e7, lon_e7)
        return self._mav.home_position_encode(lat_e7, lon_e7, alt_mm, north_m, east_m, 0.0,
                                              [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0)

    # -- Receiving

    def _forget_parser(self, key: Any) -> None:
        self._parsers.pop(key, None)

    def _on_bytes(self, data: bytes, key: Any, end_of_datagram: bool) -> None:
        if self.link_lost:
            return
        if end_of_datagram:
            parser = self._new_parser()  # a datagram holds whole frames: nothing carries over
        else:
            parser = self._parsers.get(key)
            if parser is None:
                parser = self._parsers[key] = self._new_parser()
        for msg in parser.parse_buffer(data) or ():
            if msg.get_type() == "BAD_DATA":
                self.rx_bad += 1
                continue
            try:
                self._handle(msg)
            except Exception:  # the simulator must not die of a message it does not like
                log.exception("simulated rover: handling %s failed", msg.get_type())

    def _new_parser(self) -> Any:
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        return parser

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
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
            "MISSION_REQUEST_INT": self._on_mission_request,
            "MISSION_REQUEST": self._on_mission_request,
            "MISSION_COUNT": self._on_mission_count,
            "MISSION_ITEM_INT": self._on_mission_item,
            "MISSION_ITEM": self._on_mission_item,
            "MISSION_CLEAR_ALL": self._on_mission_clear_all,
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
        if mode not in _MODES:
            return int(mavlink.MAV_RESULT_FAILED)
        if mode in _MODES_NEEDING_POSITION and not (self.ready and self.origin_e7 is not None):
            self.statustext(mavlink.MAV_SEVERITY_WARNING, f"Mode change to {_MODES[mode]} failed: requires position")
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
            if interval_ms * 800 < loop_period_us:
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

    # -- Missions

    def _mission_ack(self, msg: Any, result: int, mission_type: int = 0) -> None:
        self._send(self._mav.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(), result, mission_type))

    def _item_for_download(self, seq: int) -> _StoredItem:
        if seq == 0:
            lat_e7, lon_e7, alt_mm = self.home_e7 or (0, 0, 0)
            return _StoredItem(mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_NAV_WAYPOINT, lat_e7, lon_e7,
                               alt_mm / 1000.0)
        return self.mission[seq]

    def _on_mission_request_list(self, msg: Any) -> None:
        mission_type = int(getattr(msg, "mission_type", 0))
        if self._upload is not None:
            self._mission_ack(msg, mavlink.MAV_MISSION_DENIED, mission_type)
            return
        count = len(self.mission) if mission_type == mavlink.MAV_MISSION_TYPE_MISSION else 0
        self._send(self._mav.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), count,
                                                  mission_type))

    def _on_mission_request(self, msg: Any) -> None:
        mission_type = int(getattr(msg, "mission_type", 0))
        if self._upload is not None:
            self._mission_ack(msg, mavlink.MAV_MISSION_DENIED, mission_type)
            return
        seq = int(msg.seq)
        if mission_type != mavlink.MAV_MISSION_TYPE_MISSION or seq >= len(self.mission):
            self._mission_ack(msg, mavlink.MAV_MISSION_INVALID_SEQUENCE, mission_type)
            return
        item = self._item_for_download(seq)
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        if msg.get_type() == "MISSION_REQUEST_INT":
            self._send(self._mav.mission_item_int_encode(sysid, compid, seq, item.frame, item.command, 0,
                                                         item.autocontinue, *item.params, item.x, item.y,
                                                         item.z, mission_type))
        else:
            self._send(self._mav.mission_item_encode(sysid, compid, seq, item.frame, item.command, 0,
                                                     item.autocontinue, *item.params, item.x * 1e-7,
                                                     item.y * 1e-7, item.z, mission_type))

    def _on_mission_count(self, msg: Any) -> None:
        mission_type = int(getattr(msg, "mission_type", 0))
        if mission_type != mavlink.MAV_MISSION_TYPE_MISSION:
            self._mission_ack(msg, mavlink.MAV_MISSION_UNSUPPORTED, mission_type)
            return
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        if self._upload is not None and (self._upload.sysid, self._upload.compid) != (sysid, compid):
            self._mission_ack(msg, mavlink.MAV_MISSION_DENIED)
            return
        count = int(msg.count)
        if count == 0:
            self._upload = None
            self.mission = self.mission[:1]
            self._mission_ack(msg, mavlink.MAV_MISSION_ACCEPTED)
            return
        now = self._now()
        self._upload = _Upload(sysid, compid, count, last_request_s=now, last_receive_s=now)
        self._request_next_item()

    def _request_next_item(self) -> None:
        upload = self._upload
        assert upload is not None
        upload.last_request_s = self._now()
        self._send(self._mav.mission_request_encode(upload.sysid, upload.compid, upload.next_seq, 0))

    def _upload_tick(self, now: float) -> None:
        upload = self._upload
        assert upload is not None
        if now - upload.last_receive_s > _UPLOAD_TIMEOUT_S:
            self._upload = None
            self._send(self._mav.mission_ack_encode(upload.sysid, upload.compid,
                                                    mavlink.MAV_MISSION_OPERATION_CANCELLED, 0))
            return
        if now - upload.last_request_s > _UPLOAD_REREQUEST_S:
            self._request_next_item()

    def _on_mission_item(self, msg: Any) -> None:
        upload = self._upload
        if upload is None or int(getattr(msg, "mission_type", 0)) != mavlink.MAV_MISSION_TYPE_MISSION:
            return
        if int(msg.seq) != upload.next_seq:
            self._mission_ack(msg, mavlink.MAV_MISSION_INVALID_SEQUENCE)
            return
        if (msg.get_srcSystem(), msg.get_srcComponent()) != (upload.sysid, upload.compid):
            self._mission_ack(msg, mavlink.MAV_MISSION_DENIED)
            return
        if msg.get_type() == "MISSION_ITEM_INT":
            x, y = int(msg.x), int(msg.y)
        else:
            x, y = round(msg.x * 1e7), round(msg.y * 1e7)
        upload.items.append(_StoredItem(int(msg.frame), int(msg.command), x, y, float(msg.z),
                                        (msg.param1, msg.param2, msg.param3, msg.param4),
                                        int(msg.autocontinue)))
        upload.next_seq += 1
        upload.last_receive_s = self._now()
        if upload.next_seq < upload.count:
            self._request_next_item()
            return
        # Item 0 is home: ArduPilot keeps its own and ignores the uploaded one.
        self.mission = self.mission[:1] + upload.items[1:]
        self._upload = None
        self._mission_ack(msg, mavlink.MAV_MISSION_ACCEPTED)
        log.info("simulated rover: mission of %d items received", len(self.mission))

    def _on_mission_clear_all(self, msg: Any) -> None:
        if self._upload is not None:
            self._mission_ack(msg, mavlink.MAV_MISSION_ERROR)
            return
        self.mission = self.mission[:1]
        self._mission_ack(msg, mavlink.MAV_MISSION_ACCEPTED)


# --- The command line ----------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The simulated vehicle's options (``options_from_args`` turns them into VehicleSimOptions)."""
    d = VehicleSimOptions()
    p = PlantParams()
    group = parser.add_argument_group("simulated MAVLink vehicle")
    group.add_argument("--mavlink", "--endpoint", dest="endpoint", default=d.endpoint, metavar="ENDPOINT",
                       help="udpin:HOST:PORT, udpout:HOST:PORT or tcpin:HOST:PORT (default %(default)s)")
    group.add_argument("--sysid", type=int, default=d.system_id, help="MAVLink system id (default %(default)s)")
    group.add_argument("--compid", type=int, default=d.component_id, help="component id (default %(default)s)")
    group.add_argument("--startup-delay", type=float, default=d.startup_delay_s, metavar="S",
                       help="seconds until the EKF is ready and arming is allowed (default %(default)s)")
    group.add_argument("--wp-speed", type=float, default=d.wp_speed_mps, metavar="MPS",
                       help="WP_SPEED, the guided speed cap (default %(default)s)")
    group.add_argument("--sched-loop-rate", type=float, default=d.sched_loop_rate_hz, metavar="HZ",
                       help="SCHED_LOOP_RATE; streams are capped at 0.8x (default %(default)s)")
    group.add_argument("--guided-timeout", type=float, default=d.guided_timeout_s, metavar="S",
                       help="GUID_TIMEOUT (default %(default)s)")
    group.add_argument("--wheel-radius", type=float, default=p.wheel_radius_m, metavar="M")
    group.add_argument("--track-width", type=float, default=p.track_width_m, metavar="M")
    group.add_argument("--motor-time-constant", type=float, default=p.motor_time_constant_s, metavar="S")
    group.add_argument("--max-wheel-speed", type=float, default=p.max_wheel_speed_radps, metavar="RADPS")
    group.add_argument("--max-wheel-accel", type=float, default=p.max_wheel_accel_radps2, metavar="RADPS2")
    group.add_argument("--slip", type=float, default=p.slip_fraction, help="mean slip fraction 0..1")
    group.add_argument("--seed", type=int, default=p.seed)
    group.add_argument("--x", type=float, default=0.0, metavar="M", help="initial north position")
    group.add_argument("--y", type=float, default=0.0, metavar="M", help="initial east position")
    group.add_argument("--yaw-deg", type=float, default=0.0, metavar="DEG", help="initial heading from north")
    group.add_argument("--origin-lat", type=float, default=d.origin_lat_deg, metavar="DEG")
    group.add_argument("--origin-lon", type=float, default=d.origin_lon_deg, metavar="DEG")
    group.add_argument("--origin-alt", type=float, default=d.origin_alt_m, metavar="M")
    group.add_argument("--mission", type=Path, default=None, metavar="FILE",
                       help="YAML list of waypoints {lat_deg, lon_deg} or {x_m, y_m} (north/east of the origin)")
    group.add_argument("--fault", action="append", default=[], metavar="KIND@S[:DUR]",
                       help=f"inject a fault ({', '.join(FAULT_KINDS)}), e.g. hold@12 or linkloss@10:5")


def options_from_args(args: argparse.Namespace) -> VehicleSimOptions:
    """VehicleSimOptions from parsed arguments; raises ValueError naming a bad one."""
    plant = PlantParams(wheel_radius_m=args.wheel_radius, track_width_m=args.track_width,
                        motor_time_constant_s=args.motor_time_constant,
                        max_wheel_speed_radps=args.max_wheel_speed, max_wheel_accel_radps2=args.max_wheel_accel,
                        slip_fraction=args.slip, seed=args.seed)
    mission: tuple[MissionWaypoint, ...] = ()
    if args.mission is not None:
        mission = load_mission_file(args.mission, args.origin_lat, args.origin_lon)
    return VehicleSimOptions(
        endpoint=args.endpoint, system_id=args.sysid, component_id=args.compid,
        startup_delay_s=args.startup_delay, wp_speed_mps=args.wp_speed, sched_loop_rate_hz=args.sched_loop_rate,
        guided_timeout_s=args.guided_timeout, plant=plant,
        initial_pose=Pose2D(args.x, args.y, wrap_angle_rad(math.radians(args.yaw_deg))),
        origin_lat_deg=args.origin_lat, origin_lon_deg=args.origin_lon, origin_alt_m=args.origin_alt,
        mission=mission, faults=tuple(FaultSpec.parse(text) for text in args.fault))


async def serve(options: VehicleSimOptions) -> None:
    """Run the simulated vehicle until cancelled."""
    await SimulatedRover(options).run()
