"""What the autopilot says about itself: heartbeat, mode, arming, readiness, origin, texts."""

from __future__ import annotations

import asyncio
import logging
from collections import deque
from collections.abc import Callable

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drivers.ardupilot.geo import GeoOrigin
from drivers.ardupilot.rover import boot_heartbeat, ekf_ready, severity_level
from drivers.mavlink import MavlinkLink, MavMessage

log = logging.getLogger(__name__)

_STATUSTEXT_CHUNK_LEN = 50
_STATUSTEXT_MAX_CHUNKS = 8
#: A time since boot that goes back by more than this is a reboot; less is reordering.
REBOOT_TOLERANCE_MS = 200
#: The messages whose ``time_boot_ms`` is watched for a reboot.
_TIMED = ("SYSTEM_TIME", "ATTITUDE", "LOCAL_POSITION_NED")


class AutopilotMonitor:
    """Heartbeat, mode, arming, readiness and origin of the target autopilot, as reported.

    It also tells a reboot: a heartbeat that says the autopilot is booting (MAV_STATE_BOOT or
    UNINIT, or Rover's mode INITIALISING) after one that did not, or a ``time_boot_ms`` of
    SYSTEM_TIME, ATTITUDE or LOCAL_POSITION_NED that goes back by more than
    :data:`REBOOT_TOLERANCE_MS`. Listeners given to :meth:`on_reboot` hear why.
    """

    def __init__(self, link: MavlinkLink, *, log_statustext: bool = False) -> None:
        self.heartbeat_monotonic_s: float | None = None
        self.custom_mode: int | None = None
        self.armed = False
        self.system_status: int | None = None
        #: What the latest heartbeat says of a boot in progress (``"mode INITIALISING"``), or None.
        self.booting: str | None = None
        #: When a reboot was last seen (monotonic), and why.
        self.reboot_monotonic_s: float | None = None
        self.reboot_why: str | None = None
        self._boot_ms: dict[str, int] = {}
        self._heard_running = False
        self._reboot_listeners: list[Callable[[str], None]] = []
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
        for msg_type in _TIMED:
            link.subscribe(msg_type, self._on_timed)

    async def wait_for(self, condition: Callable[[], bool]) -> None:
        """Return once ``condition()`` holds, re-checked after every report from the autopilot."""
        while not condition():
            self._changed.clear()
            await self._changed.wait()

    def on_heartbeat(self, listener: Callable[[], None]) -> None:
        """Call ``listener()`` after each autopilot heartbeat is taken in."""
        self._heartbeat_listeners.append(listener)

    def on_reboot(self, listener: Callable[[str], None]) -> None:
        """Call ``listener(why)`` when a reboot is seen (before the heartbeat listeners hear that
        heartbeat, when a heartbeat shows it)."""
        self._reboot_listeners.append(listener)

    def _on_heartbeat(self, msg: MavMessage, t: float) -> None:
        if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
            return  # a companion computer or a GCS sharing the component id, not the autopilot
        self.heartbeat_monotonic_s = t
        self.custom_mode = int(msg.custom_mode)
        self.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        self.system_status = int(msg.system_status)
        self.booting = boot_heartbeat(self.custom_mode, self.system_status)
        if self.booting is None:
            self._heard_running = True
        elif self._heard_running:  # booting again after it had run: a restart
            self._heard_running = False
            self._rebooted(t, f"its heartbeat says {self.booting}")
        self._changed.set()
        for listener in self._heartbeat_listeners:
            listener()

    def _on_timed(self, msg: MavMessage, t: float) -> None:
        msg_type, time_boot_ms = msg.get_type(), int(msg.time_boot_ms)
        last = self._boot_ms.get(msg_type)
        if last is not None and last - time_boot_ms > REBOOT_TOLERANCE_MS:
            self._rebooted(t, f"{msg_type} time_boot_ms went back from {last} to {time_boot_ms}")
            last = None
        if last is None or time_boot_ms > last:
            self._boot_ms[msg_type] = time_boot_ms

    def _rebooted(self, t: float, why: str) -> None:
        self.reboot_monotonic_s, self.reboot_why = t, why
        self._boot_ms.clear()  # every clock restarted: the others' next times are not a second reboot
        self._changed.set()
        for listener in self._reboot_listeners:
            listener(why)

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
            log.log(severity_level(severity), "autopilot says: %s", text)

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

