"""The autopilot's mission and origin, and the waypoints as local metres.

:func:`download_mission` fetches the mission; :func:`mission_to_local_polyline`
reads the vehicle's origin and turns the waypoints into north/east metres
about it (:func:`waypoints_to_local` is the conversion alone).
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drivers.ardupilot.geo import GeoOrigin, global_to_local_ne
from drivers.interfaces import DriverOperationError, DriverTimeoutError
from drivers.mavlink import MavlinkLink, MavMessage, command_name, result_name

log = logging.getLogger(__name__)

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



# --- After a reboot --------------------------------------------------------------------------

class StartFrame:
    """The origin (and, when the path is the mission, the mission) the run started with, to compare
    with what the autopilot has after a reboot: a new EKF origin moves every local coordinate, and a
    mission changed on the vehicle is another path.

    :meth:`remember` takes what was read at the start; :meth:`changes` reads both again and says
    what differs (empty when nothing does). ``take_new`` makes a changed origin the new baseline
    instead (a changed mission is never taken over mid-run: the path was built from the old one).
    """

    def __init__(self, link: MavlinkLink, *, take_new: bool = False, timeout_s: float = 1.5,
                 retries: int = 5) -> None:
        self._link = link
        self._take_new = take_new
        self._timeout_s = timeout_s
        self._retries = retries
        self.origin: GeoOrigin | None = None
        self.items: list[MissionItem] | None = None

    def remember(self, origin: GeoOrigin, items: Sequence[MissionItem] | None = None) -> None:
        self.origin = origin
        self.items = list(items) if items is not None else None

    async def changes(self) -> list[str]:
        """What changed since :meth:`remember`; raises DriverTimeoutError/DriverOperationError when the
        autopilot does not answer yet (ask again later)."""
        if self.origin is None:
            return []  # the run had not started: nothing to compare with
        found: list[str] = []
        origin = await read_origin(self._link, timeout_s=self._timeout_s, retries=self._retries)
        if (origin.lat_e7, origin.lon_e7) != (self.origin.lat_e7, self.origin.lon_e7):
            north_m, east_m = global_to_local_ne(self.origin, origin.lat_e7, origin.lon_e7)
            moved = (f"its origin moved {math.hypot(north_m, east_m):.2f} m ({north_m:+.2f} m north, "
                     f"{east_m:+.2f} m east: {origin.lat_deg:.7f}, {origin.lon_deg:.7f} from {origin.source})")
            if self._take_new:
                log.warning("after the reboot %s; taking the new origin (mavlink.after_reboot: take_new)", moved)
                self.origin = origin
            else:
                found.append(moved)
        if self.items is not None:
            items = await download_mission(self._link, timeout_s=self._timeout_s, retries=self._retries)
            difference = _mission_difference(self.items, items)
            if difference:
                found.append(f"its mission changed ({difference})")
        return found


def _mission_difference(before: Sequence[MissionItem], after: Sequence[MissionItem]) -> str | None:
    if len(before) != len(after):
        return f"{len(before)} items before, {len(after)} now"
    for old, new in zip(before, after, strict=True):
        if old.seq == 0:
            continue  # home: ArduPilot resets it at boot
        if (old.frame, old.command, old.x, old.y, old.param1, old.param2) != (
                new.frame, new.command, new.x, new.y, new.param1, new.param2):
            return (f"item {old.seq} was {old.command_name} at {old.x}, {old.y}; now {new.command_name} at "
                    f"{new.x}, {new.y}")
    return None
