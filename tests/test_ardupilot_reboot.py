"""An autopilot restart while commanding is named as a reboot, not as a pilot taking over.

Against the simulated vehicle and a hand-made autopilot (raw pymavlink) on loopback UDP.
"""

from __future__ import annotations

import asyncio
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drivers.ardupilot import MODE_GUIDED, MODE_MANUAL, AutopilotMonitor, GuidedVelocity
from drivers.ardupilot.guided import REBOOT_CONFIRM_S
from drivers.ardupilot.rover import MODE_INITIALISING, boot_heartbeat
from tests.test_ardupilot import (
    GUARD_S,
    drive,
    eventually,
    raw_autopilot,
    run,
    running_link,
    stream,
    vehicle_and_link,
)


def test_a_heartbeat_says_booting_by_its_status_or_rovers_initialising_mode() -> None:
    assert boot_heartbeat(MODE_INITIALISING, mavlink.MAV_STATE_CALIBRATING) == "mode INITIALISING"
    assert boot_heartbeat(MODE_MANUAL, mavlink.MAV_STATE_BOOT) == "status BOOT"
    assert boot_heartbeat(MODE_MANUAL, mavlink.MAV_STATE_UNINIT) == "status UNINIT"
    assert boot_heartbeat(MODE_MANUAL, mavlink.MAV_STATE_ACTIVE) is None
    assert boot_heartbeat(MODE_GUIDED, mavlink.MAV_STATE_CALIBRATING) is None  # a calibration, not a boot


def test_the_monitor_sees_a_reboot_in_the_heartbeat_and_in_time_since_boot() -> None:
    async def main() -> None:
        async with running_link("udpin:127.0.0.1:0") as link:
            ap = await raw_autopilot(link)  # (its first heartbeat binds the link, before the monitor listens)
            monitor = AutopilotMonitor(link)
            heard: list[str] = []
            monitor.on_reboot(heard.append)

            def heartbeat(mode: int, status: int) -> None:
                ap.send(ap.mav.heartbeat_encode(mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode, status))

            def system_time(t_ms: int) -> None:
                ap.send(ap.mav.system_time_encode(0, t_ms))

            # Booting from the first heartbeat on is a first boot, not a reboot.
            heartbeat(MODE_INITIALISING, mavlink.MAV_STATE_CALIBRATING)
            await eventually(lambda: monitor.booting == "mode INITIALISING", "the boot heartbeat")
            heartbeat(MODE_MANUAL, mavlink.MAV_STATE_ACTIVE)
            await eventually(lambda: monitor.booting is None, "the running heartbeat")
            assert heard == []
            # Booting again after running: a reboot.
            heartbeat(MODE_INITIALISING, mavlink.MAV_STATE_CALIBRATING)
            await eventually(lambda: len(heard) == 1, "the reboot by heartbeat")
            assert heard[0] == "its heartbeat says mode INITIALISING"
            # Time since boot: forward, a little back (reordering), then back by seconds (a reboot).
            for t_ms in (60_000, 61_000, 60_900):
                system_time(t_ms)
            ap.attitude(61_000, yaw=0.0)
            await asyncio.sleep(0.2)
            assert len(heard) == 1
            system_time(1_500)
            await eventually(lambda: len(heard) == 2, "the reboot by SYSTEM_TIME")
            assert heard[1] == "SYSTEM_TIME time_boot_ms went back from 61000 to 1500"
            # That reboot restarted every clock: the attitude's next small time is the same reboot.
            ap.attitude(1_600, yaw=0.0)
            await asyncio.sleep(0.2)
            assert len(heard) == 2
            ap.attitude(300, yaw=0.0)  # but going back again is another
            await eventually(lambda: len(heard) == 3, "the reboot by ATTITUDE")
            assert monitor.reboot_why == "ATTITUDE time_boot_ms went back from 1600 to 300"

    run(main())


def test_an_autopilot_reboot_while_commanding_is_a_reboot_fault_not_a_takeover() -> None:
    async def main() -> None:
        async with vehicle_and_link() as (rover, link):
            actuator = GuidedVelocity(link, set_guided_and_arm=True)
            await asyncio.wait_for(actuator.wait_available(), GUARD_S)
            await actuator.arm()
            await stream(actuator, 0.5, 0.0, 0.3)
            sent = rover.received["SET_POSITION_TARGET_LOCAL_NED"]
            # The simulated autopilot comes back disarmed in MANUAL with its clock from zero.
            rover.reboot(startup_delay_s=5.0)
            await eventually(lambda: actuator.fault() is not None, "the reboot fault")
            fault = actuator.fault()
            assert fault is not None and not fault.takeover, fault
            assert fault.cause.startswith("autopilot rebooted while commanding (") and "time_boot_ms went back" \
                in fault.cause, fault.cause
            await stream(actuator, 0.5, 0.0, 0.3)
            assert rover.received["SET_POSITION_TARGET_LOCAL_NED"] == sent  # nothing more went out
            assert actuator.fault() == fault  # it lasts: a fresh autopilot is not taken up by itself

    run(main())


def test_a_pilot_leaving_guided_and_disarming_at_once_is_a_takeover_once_the_clock_shows_no_reboot() -> None:
    async def main() -> None:
        async with vehicle_and_link() as (rover, link):
            actuator = GuidedVelocity(link, set_guided_and_arm=True)
            await asyncio.wait_for(actuator.wait_available(), GUARD_S)
            await actuator.arm()
            await stream(actuator, 0.5, 0.0, 0.3)
            sent = rover.received["SET_POSITION_TARGET_LOCAL_NED"]
            rover.pilot_disarm()
            rover.pilot_set_mode(MODE_MANUAL)  # its immediate heartbeat shows both at once
            started = time.monotonic()
            await eventually(lambda: actuator.monitor.custom_mode == MODE_MANUAL, "the heartbeat in MANUAL")
            # Undecided: no fault yet, but nothing goes out.
            assert actuator.fault() is None
            actuator.send(drive(0.5, 0.0))
            assert actuator.counters()["targets_suppressed"] == 1
            await eventually(lambda: actuator.fault() is not None, "the takeover fault")
            fault = actuator.fault()
            assert fault is not None and fault.takeover and "mode MANUAL and disarmed" in fault.cause, fault
            # It waited for the autopilot's clock, which kept running (no reboot).
            assert time.monotonic() - started >= REBOOT_CONFIRM_S
            assert rover.received["SET_POSITION_TARGET_LOCAL_NED"] == sent

    run(main())
