"""Builds the daemon's drivers from its config: one table entry per kind.

A driver module is imported only when its kind is chosen, so a missing vendor
library breaks only that kind. Nothing here opens anything: the runtime enters
the links and starts their receive tasks.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from drivers.interfaces import Actuator, Link, PoseSource, RawTap
from service.config import (
    ConfigError,
    DaemonConfig,
    MissionReference,
    build_reference,
    build_waypoint_path,
    resolve_path,
)
from service.runtime import ReferenceFactory
from service.tracking.paths import Reference
from service.tracking.types import Pose2D

if TYPE_CHECKING:  # the MAVLink driver is imported only when a MAVLink kind is chosen
    from drivers.mavlink import MavlinkLink

log = logging.getLogger(__name__)


@dataclass
class Assembly:
    links: list[Link]
    pose_source: PoseSource
    actuator: Actuator
    reference_factory: ReferenceFactory
    #: Driver objects by name, for counters in the summary.
    named: dict[str, object] = field(default_factory=dict)


def _odrive_link(config: DaemonConfig, base_dir: Path, tap: RawTap | None) -> Link:
    from drivers.odrive import AxisConfig, OdriveCanLink

    can = config.can
    return OdriveCanLink(
        interface=can.interface, channel=can.channel, bitrate=can.bitrate,
        dbc_path=resolve_path(can.dbc, base_dir),
        left=AxisConfig(node_id=can.left.node_id, direction=can.left.direction),
        right=AxisConfig(node_id=can.right.node_id, direction=can.right.direction),
        gear_ratio=can.gear_ratio, heartbeat_timeout_s=can.heartbeat_timeout_s, tap=tap)


def _mavlink_link(config: DaemonConfig, base_dir: Path, tap: RawTap | None) -> Link:
    from drivers.mavlink import MavlinkLink
    from drivers.mavlink.signing import load_key

    mav = config.mavlink
    key = load_key(resolve_path(mav.signing_key_file, base_dir)) if mav.signing_key_file else None
    return MavlinkLink(endpoint=mav.endpoint, source_system=mav.source_system,
                       source_component=mav.source_component, target_system=mav.target_system,
                       target_component=mav.target_component, tap=tap, signing_key=key,
                       signing_link_id=mav.signing_link_id, peer_address=mav.peer(),
                       rebind_after_silence_s=mav.rebind_after_silence_s, link_lost_s=link_lost_s(config))


def link_lost_s(config: DaemonConfig) -> float:
    """How long the MAVLink link may be silent before it counts as lost (see MavlinkConfig.link_lost_s)."""
    if config.mavlink.link_lost_s is not None:
        return config.mavlink.link_lost_s
    if config.pose_source.kind == "mavlink":
        return 0.8 * config.failsafe.pose_stale_s
    return config.mavlink.heartbeat_timeout_s


def needs_can(config: DaemonConfig) -> bool:
    return config.pose_source.kind == "wheel_odometry" or config.actuator.kind == "odrive"


def needs_mavlink(config: DaemonConfig) -> bool:
    return "mavlink" in (config.pose_source.kind, config.actuator.kind)


def _first_line(text: str, limit: int = 240) -> str:
    line = text.strip().splitlines()[0] if text.strip() else text
    line = line.encode("ascii", "backslashreplace").decode("ascii")  # a garbage file's bytes, shown as escapes
    return line if len(line) <= limit else line[:limit] + "..."


def preflight(config: DaemonConfig, base_dir: Path, source: str) -> Reference | None:
    """Everything in a config that can be checked without a device, checked now: the path
    (waypoint files, expressions over their whole domain) and the DBC. Raises a one-line
    :class:`ConfigError` naming the config file, the field and what is wrong. Returns the
    path's reference (None for a mission, which comes from the autopilot)."""
    reference: Reference | None = None
    path = config.control.path
    if not isinstance(path, MissionReference):
        try:
            reference = build_reference(path, base_dir, config.rover)
        except ConfigError as exc:
            raise ConfigError(f"{source}: control.path: {exc}") from None
        except (ValueError, ArithmeticError) as exc:  # the path's own checks, an expression refused
            raise ConfigError(f"{source}: control.path: {_first_line(str(exc))}") from None
    if needs_mavlink(config):
        from drivers.mavlink.endpoints import parse_endpoint

        try:
            parse_endpoint(config.mavlink.endpoint)
        except ValueError as exc:  # else the link's constructor raised it, after the recorder opened: exit 4
            raise ConfigError(f"{source}: mavlink.endpoint: {_first_line(str(exc))}") from None
    if needs_can(config):
        from drivers.interfaces import DriverInitError
        from drivers.odrive.codec import CanSimpleCodec

        try:
            CanSimpleCodec.load(resolve_path(config.can.dbc, base_dir))
        except DriverInitError as exc:
            raise ConfigError(f"{source}: can.dbc: {_first_line(str(exc))}") from None
    return reference


def assemble(config: DaemonConfig, base_dir: Path, tap: RawTap | None = None, *,
             reference: Reference | None = None) -> Assembly:
    """The links and roles the config asks for. ``reference`` is the one :func:`preflight`
    built (built here when not given)."""
    links: dict[str, Link] = {}
    if needs_can(config):
        links["can"] = _odrive_link(config, base_dir, tap)
    if needs_mavlink(config):
        links["mavlink"] = _mavlink_link(config, base_dir, tap)

    mavlink_link: MavlinkLink | None = None
    if needs_mavlink(config):
        from drivers.mavlink import MavlinkLink

        link = links["mavlink"]
        assert isinstance(link, MavlinkLink)
        mavlink_link = link

    start_frame = None
    if config.pose_source.kind == "mavlink":
        from drivers.ardupilot.mission import StartFrame

        assert mavlink_link is not None
        start_frame = StartFrame(mavlink_link, take_new=config.mavlink.after_reboot == "take_new",
                                 timeout_s=config.mavlink.mission_timeout_s, retries=config.mavlink.mission_retries)

    pose_source: PoseSource
    if config.pose_source.kind == "wheel_odometry":
        from drivers.odrive import OdriveCanLink, WheelOdometry

        can_link = links["can"]
        assert isinstance(can_link, OdriveCanLink)
        pose_source = WheelOdometry(can_link, wheel_radius_m=config.rover.wheel_radius_m,
                                    track_width_m=config.rover.track_width_m,
                                    initial_pose=config.pose_source.initial_pose.to_pose(),
                                    max_wheel_speed_radps=2.0 * config.rover.limits.max_wheel_speed_mps
                                    / config.rover.wheel_radius_m)
    else:
        from drivers.ardupilot import AutopilotPose

        assert mavlink_link is not None
        # EKF_STATUS_REPORT doubles as the link's pulse when the pose streams stop: at three or more
        # per link_lost_s, silence of everything means the link, and a pose alone stopping is a stale pose.
        pose_source = AutopilotPose(mavlink_link, stream_rate_hz=config.mavlink.stream_rate_hz,
                                    command_timeout_s=config.mavlink.command_timeout_s,
                                    command_retries=config.mavlink.command_retries,
                                    ekf_status_rate_hz=max(2.0, 3.0 / link_lost_s(config)),
                                    min_stream_rate_hz=config.mavlink.min_stream_rate_hz,
                                    after_reboot=start_frame.changes if start_frame is not None else None)

    actuator: Actuator
    if config.actuator.kind == "odrive":
        from drivers.odrive import OdriveCanLink, OdriveWheels

        can_link = links["can"]
        assert isinstance(can_link, OdriveCanLink)
        actuator = OdriveWheels(can_link, arm_timeout_s=config.can.arm_timeout_s,
                                max_receive_lag_s=config.can.max_receive_lag_s)
    else:
        from drivers.ardupilot import GuidedVelocity

        mav = config.mavlink
        assert mavlink_link is not None
        actuator = GuidedVelocity(mavlink_link, set_guided_and_arm=mav.set_guided_and_arm,
                                  hold_on_stop=mav.hold_on_stop, heartbeat_timeout_s=mav.heartbeat_timeout_s,
                                  command_timeout_s=mav.command_timeout_s, command_retries=mav.command_retries)

    path = config.control.path
    if isinstance(path, MissionReference):
        assert mavlink_link is not None
        mission_link: MavlinkLink = mavlink_link

        async def mission_reference(robot: Pose2D) -> Reference:
            from drivers.ardupilot import download_mission, read_origin, waypoints_to_local

            mav = config.mavlink
            items = await download_mission(mission_link, timeout_s=mav.mission_timeout_s, retries=mav.mission_retries)
            origin = await read_origin(mission_link)
            log.info("mission: origin %.7f, %.7f from %s", origin.lat_deg, origin.lon_deg, origin.source)
            if start_frame is not None:
                start_frame.remember(origin, items)
            points = waypoints_to_local(items, origin)
            if path.start_from_robot:
                points = [(robot.x_m, robot.y_m), *points]
            log.info("mission: %d waypoints -> a %d-point local polyline", len(items), len(points))
            # Planning fits a curve at every corner (several ms each): off the loop, which keeps the
            # links, the heartbeat and the watchdog served meanwhile.
            return await asyncio.to_thread(build_waypoint_path, points, path, config.rover)

        factory: ReferenceFactory = mission_reference
    else:
        fixed: Reference = (reference if reference is not None
                            else build_reference(path, base_dir, config.rover))

        async def fixed_reference(robot: Pose2D) -> Reference:
            if start_frame is not None and mavlink_link is not None:
                # The path is in the autopilot's local frame: remember its origin, to see it move at a reboot.
                from drivers.ardupilot import read_origin
                from drivers.interfaces import DriverError

                try:
                    start_frame.remember(await read_origin(mavlink_link))
                except DriverError as exc:
                    log.warning("the autopilot's origin is unknown (%s): a new origin after a reboot will not be "
                                "seen", exc)
            return fixed

        factory = fixed_reference
    return Assembly(list(links.values()), pose_source, actuator, factory, dict(links))
