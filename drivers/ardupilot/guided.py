"""Guided velocity control of ArduPilot Rover as an actuator.

:class:`GuidedVelocity` (an :class:`Actuator`) waits for the autopilot to be
ready (heartbeat, EKF, pre-arm checks, an origin), sets GUIDED and arms when
configured to (else waits for a pilot to), streams SET_POSITION_TARGET_LOCAL_NED
in MAV_FRAME_BODY_NED with forward speed and yaw rate, and reports a pilot
taking over, the autopilot rebooting, or the heartbeat stopping.

The type mask of the targets is :data:`~drivers.ardupilot.rover.TYPE_MASK_SPEED_AND_YAW_RATE`.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable, Sequence

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drivers.ardupilot.geo import GeoOrigin
from drivers.ardupilot.monitor import AutopilotMonitor
from drivers.ardupilot.rover import MODE_GUIDED, MODE_HOLD, TYPE_MASK_SPEED_AND_YAW_RATE, mode_name
from drivers.interfaces import Actuator, DriverOperationError, DriverTimeoutError, Fault
from drivers.mavlink import MavlinkLink, result_name
from drivers.mavlink.packing import FramePacker
from service.tracking.types import DriveCommand

log = logging.getLogger(__name__)

#: How long a heartbeat that shows GUIDED left *and* the vehicle disarmed waits for the autopilot's
#: clock (SYSTEM_TIME, ATTITUDE: about 1 Hz right after a boot) to say whether it rebooted.
REBOOT_CONFIRM_S = 1.5

_TARGET_PACKER = FramePacker(mavlink.MAVLink_set_position_target_local_ned_message)


class GuidedVelocity(Actuator):
    """Drives ArduPilot Rover in GUIDED with a forward speed and a yaw rate each cycle.

    With ``set_guided_and_arm`` the actuator sets GUIDED and arms itself;
    otherwise :meth:`arm` waits until a pilot has done both. Once commanding,
    a mode other than GUIDED or a disarm is a takeover: :meth:`fault` reports
    it (``takeover=True``) until the heartbeat shows GUIDED and armed again,
    and no target goes out until :meth:`arm` has succeeded again, so control
    handed back to us is taken up only when the daemon asks for it.

    An autopilot restart is not a takeover: a fresh autopilot also reports a mode
    other than GUIDED, disarmed. A heartbeat that says it is booting, or a
    ``time_boot_ms`` that went back (:class:`AutopilotMonitor`), is a reboot: the
    fault names it and is not a takeover (the daemon stops as for a lost link),
    and it lasts until :meth:`arm`. A heartbeat that shows GUIDED left and the
    vehicle disarmed at once is what a restart looks like (a pilot's mode change
    is announced at once and keeps it armed; a disarm keeps the mode): targets
    stop at once, and the autopilot's clock has :data:`REBOOT_CONFIRM_S` to show
    a reboot before it counts as a takeover.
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
        self._monitor.on_reboot(self._on_reboot)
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
        self._reboot: Fault | None = None
        #: Since when a heartbeat showing GUIDED left and disarmed at once awaits the clock, and its cause.
        self._undecided: tuple[float, str] | None = None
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
        self._takeover = self._reboot = self._undecided = None
        self._commanding = True
        log.info("%s: commanding the autopilot in GUIDED", self.name)

    def send(self, command: DriveCommand) -> None:
        v_mps, w_radps = command.twist.v_mps, command.twist.w_radps
        if not (math.isfinite(v_mps) and math.isfinite(w_radps)):
            self._counts["targets_non_finite"] += 1
            return
        if not self._commanding or self._takeover is not None or self._reboot is not None:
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
        link_fault = self._link.fault()
        if link_fault is not None:
            return link_fault
        age = self._monitor.heartbeat_age_s(time.monotonic())
        if age is None:
            return Fault("no autopilot heartbeat heard yet")
        if age > self._heartbeat_timeout_s:
            return Fault(f"autopilot heartbeat lost ({age:.1f} s without one, limit "
                         f"{self._heartbeat_timeout_s:g} s)")
        if self._reboot is not None:
            return self._reboot
        if self._undecided is not None:
            since_s, cause = self._undecided
            if time.monotonic() - since_s <= REBOOT_CONFIRM_S:
                return None  # targets are already stopped; the autopilot's clock has not spoken yet
            self._undecided = None
            self._takeover = Fault(cause, takeover=True)
            log.warning("%s: %s", self.name, cause)
        return self._takeover

    # -- Internals

    def _on_reboot(self, why: str) -> None:
        if not (self._commanding or self._undecided is not None) or self._reboot is not None:
            return
        self._commanding, self._undecided = False, None
        self._reboot = Fault(f"autopilot rebooted while commanding ({why}): it restarts disarmed and out of "
                             "GUIDED; not re-armed")
        log.warning("%s: %s", self.name, self._reboot.cause)

    def _check_takeover(self) -> None:
        mode, armed = self._monitor.custom_mode, self._monitor.armed
        if self._reboot is not None or self._undecided is not None:
            return  # decided by arm() and by the autopilot's clock, not by its modes
        if self._takeover is not None:
            if mode == MODE_GUIDED and armed:
                log.info("%s: control handed back (GUIDED and armed again); targets resume after arm()", self.name)
                self._takeover = None
            return
        if not self._commanding:
            return
        if mode != MODE_GUIDED and not armed:
            self._commanding = False
            self._undecided = (time.monotonic(), f"pilot took over: mode {mode_name(mode)} and disarmed "
                               "(GUIDED left while commanding; the autopilot's clock showed no reboot)")
            log.warning("%s: GUIDED left and disarmed at once (mode %s): targets stopped; a reboot or a pilot?",
                        self.name, mode_name(mode))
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
        link = self._link
        # SET_POSITION_TARGET_LOCAL_NED's fields in set_position_target_local_ned_encode's order, packed
        # without a pymavlink message object (the same frame: drivers.mavlink.packing).
        values = (link.time_boot_ms(), link.target_system, link.target_component,
                  mavlink.MAV_FRAME_BODY_NED, TYPE_MASK_SPEED_AND_YAW_RATE,
                  0.0, 0.0, 0.0,          # x, y, z: ignored
                  v_mps, 0.0, 0.0,        # vx forward, vy = 0 (used, see the module doc), vz ignored
                  0.0, 0.0, 0.0,          # acceleration: ignored
                  0.0, w_radps)           # yaw ignored, yaw rate (NED, clockwise positive)
        if link.send_values(_TARGET_PACKER, values):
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

