"""The simulated vehicle's missions, both ways, as ArduPilot serves them (item 0 is home).

Download: MISSION_REQUEST_LIST -> MISSION_COUNT, then MISSION_REQUEST_INT (or MISSION_REQUEST) ->
MISSION_ITEM_INT (MISSION_ITEM). Upload: MISSION_COUNT answered with MISSION_REQUEST for each item,
re-requested after 1 s and cancelled after 8 s of silence; MISSION_CLEAR_ALL keeps home.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

log = logging.getLogger(__name__)

_UPLOAD_REREQUEST_S = 1.0
_UPLOAD_TIMEOUT_S = 8.0


@dataclass
class StoredItem:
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
    items: list[StoredItem] = field(default_factory=list)
    last_request_s: float = 0.0
    last_receive_s: float = 0.0


class MissionServer:
    """The stored mission and an upload in progress; ``send`` packs and sends a message."""

    def __init__(self, mav: Any, send: Callable[[Any], None], now: Callable[[], float],
                 home: Callable[[], tuple[int, int, int] | None], waypoints: list[StoredItem]) -> None:
        self._mav = mav
        self._send = send
        self._now = now
        self._home = home
        self.mission: list[StoredItem] = [StoredItem(mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_NAV_WAYPOINT, 0, 0, 0),
                                          *waypoints]
        self._upload: _Upload | None = None

    def handlers(self) -> dict[str, Callable[[Any], None]]:
        return {
            "MISSION_REQUEST_LIST": self.on_mission_request_list,
            "MISSION_REQUEST_INT": self.on_mission_request,
            "MISSION_REQUEST": self.on_mission_request,
            "MISSION_COUNT": self.on_mission_count,
            "MISSION_ITEM_INT": self.on_mission_item,
            "MISSION_ITEM": self.on_mission_item,
            "MISSION_CLEAR_ALL": self.on_mission_clear_all,
        }

    def reset(self) -> None:
        """A reboot: an upload in progress is lost."""
        self._upload = None

    def maybe_tick(self, now: float) -> None:
        if self._upload is not None:
            self.tick(now)

    def _ack(self, msg: Any, result: int, mission_type: int = 0) -> None:
        self._send(self._mav.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(), result, mission_type))

    def _item_for_download(self, seq: int) -> StoredItem:
        if seq == 0:
            lat_e7, lon_e7, alt_mm = self._home() or (0, 0, 0)
            return StoredItem(mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_NAV_WAYPOINT, lat_e7, lon_e7,
                               alt_mm / 1000.0)
        return self.mission[seq]

    def on_mission_request_list(self, msg: Any) -> None:
        mission_type = int(getattr(msg, "mission_type", 0))
        if self._upload is not None:
            self._ack(msg, mavlink.MAV_MISSION_DENIED, mission_type)
            return
        count = len(self.mission) if mission_type == mavlink.MAV_MISSION_TYPE_MISSION else 0
        self._send(self._mav.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), count,
                                                  mission_type))

    def on_mission_request(self, msg: Any) -> None:
        mission_type = int(getattr(msg, "mission_type", 0))
        if self._upload is not None:
            self._ack(msg, mavlink.MAV_MISSION_DENIED, mission_type)
            return
        seq = int(msg.seq)
        if mission_type != mavlink.MAV_MISSION_TYPE_MISSION or seq >= len(self.mission):
            self._ack(msg, mavlink.MAV_MISSION_INVALID_SEQUENCE, mission_type)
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

    def on_mission_count(self, msg: Any) -> None:
        mission_type = int(getattr(msg, "mission_type", 0))
        if mission_type != mavlink.MAV_MISSION_TYPE_MISSION:
            self._ack(msg, mavlink.MAV_MISSION_UNSUPPORTED, mission_type)
            return
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        if self._upload is not None and (self._upload.sysid, self._upload.compid) != (sysid, compid):
            self._ack(msg, mavlink.MAV_MISSION_DENIED)
            return
        count = int(msg.count)
        if count == 0:
            self._upload = None
            self.mission = self.mission[:1]
            self._ack(msg, mavlink.MAV_MISSION_ACCEPTED)
            return
        now = self._now()
        self._upload = _Upload(sysid, compid, count, last_request_s=now, last_receive_s=now)
        self._request_next_item()

    def _request_next_item(self) -> None:
        upload = self._upload
        assert upload is not None
        upload.last_request_s = self._now()
        self._send(self._mav.mission_request_encode(upload.sysid, upload.compid, upload.next_seq, 0))

    def tick(self, now: float) -> None:
        upload = self._upload
        assert upload is not None
        if now - upload.last_receive_s > _UPLOAD_TIMEOUT_S:
            self._upload = None
            self._send(self._mav.mission_ack_encode(upload.sysid, upload.compid,
                                                    mavlink.MAV_MISSION_OPERATION_CANCELLED, 0))
            return
        if now - upload.last_request_s > _UPLOAD_REREQUEST_S:
            self._request_next_item()

    def on_mission_item(self, msg: Any) -> None:
        upload = self._upload
        if upload is None or int(getattr(msg, "mission_type", 0)) != mavlink.MAV_MISSION_TYPE_MISSION:
            return
        if int(msg.seq) != upload.next_seq:
            self._ack(msg, mavlink.MAV_MISSION_INVALID_SEQUENCE)
            return
        if (msg.get_srcSystem(), msg.get_srcComponent()) != (upload.sysid, upload.compid):
            self._ack(msg, mavlink.MAV_MISSION_DENIED)
            return
        if msg.get_type() == "MISSION_ITEM_INT":
            x, y = int(msg.x), int(msg.y)
        else:
            x, y = round(msg.x * 1e7), round(msg.y * 1e7)
        upload.items.append(StoredItem(int(msg.frame), int(msg.command), x, y, float(msg.z),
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
        self._ack(msg, mavlink.MAV_MISSION_ACCEPTED)
        log.info("simulated rover: mission of %d items received", len(self.mission))

    def on_mission_clear_all(self, msg: Any) -> None:
        if self._upload is not None:
            self._ack(msg, mavlink.MAV_MISSION_ERROR)
            return
        self.mission = self.mission[:1]
        self._ack(msg, mavlink.MAV_MISSION_ACCEPTED)
