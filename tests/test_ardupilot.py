"""The ArduPilot roles against the simulated vehicle (and raw pymavlink peers) on loopback sockets."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import AsyncIterator, Callable, Coroutine
from typing import Any, cast

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drivers.ardupilot import (
    MODE_GUIDED,
    MODE_HOLD,
    TYPE_MASK_SPEED_AND_YAW_RATE,
    AutopilotPose,
    GeoOrigin,
    GuidedVelocity,
    MissionItem,
    download_mission,
    mission_to_local_polyline,
    read_origin,
    waypoints_to_local,
)
from drivers.interfaces import DriverOperationError
from drivers.mavlink import MavlinkLink
from service.tracking.types import DriveCommand, Pose2D, Twist2D, WheelSpeeds
from sim.mavlink_vehicle import SimulatedRover, VehicleSimOptions

GUARD_S = 15.0


def run(coro: Coroutine[Any, Any, Any], timeout_s: float = 60.0) -> Any:
    return asyncio.run(asyncio.wait_for(coro, timeout_s))


async def eventually(condition: Callable[[], bool], what: str, timeout_s: float = GUARD_S) -> None:
    """Wait (a guard, not a measurement) until ``condition()`` holds."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.02)


@contextlib.asynccontextmanager
async def running_link(endpoint: str, **options: Any) -> AsyncIterator[MavlinkLink]:
    link = MavlinkLink(endpoint, 1, 191, 1, 1, heartbeat_period_s=0.2, **options)
    async with link:
        task = asyncio.create_task(link.run())
        try:
            yield link
        finally:
            await link.close()
            await asyncio.wait_for(task, GUARD_S)


@contextlib.asynccontextmanager
async def vehicle_and_link(**options: Any) -> AsyncIterator[tuple[SimulatedRover, MavlinkLink]]:
    """The link listens (udpin); the simulated vehicle sends to it (udpout), as SITL's --out does."""
    async with running_link("udpin:127.0.0.1:0") as link:
        address = link.local_address()
        assert address is not None
        options.setdefault("startup_delay_s", 0.3)
        options.setdefault("default_stream_rate_hz", 5.0)  # ArduPilot's 1 Hz only makes tests wait
        async with SimulatedRover(VehicleSimOptions(endpoint=f"udpout:127.0.0.1:{address[1]}", **options)) as rover:
            yield rover, link


def drive(v_mps: float, w_radps: float) -> DriveCommand:
    return DriveCommand(Twist2D(v_mps, w_radps), WheelSpeeds(0.0, 0.0))


async def stream(actuator: GuidedVelocity, v_mps: float, w_radps: float, duration_s: float) -> None:
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        actuator.send(drive(v_mps, w_radps))
        await asyncio.sleep(0.05)


# --- The type mask -------------------------------------------------------------------------

def test_type_mask_uses_vx_vy_and_yaw_rate_and_ignores_the_rest() -> None:
    mask = TYPE_MASK_SPEED_AND_YAW_RATE
    used = (mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE, mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE,
            mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
    ignored = (mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE, mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE,
               mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE, mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE,
               mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE, mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE,
               mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE, mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE)
    assert not any(mask & bit for bit in used)
    assert all(mask & bit for bit in ignored)


# --- Pose ----------------------------------------------------------------------------------

def test_pose_rates_are_requested_and_acked() -> None:
    async def main() -> None:
        initial = Pose2D(3.0, -2.0, 0.5)
        async with vehicle_and_link(initial_pose=initial) as (rover, link):
            pose = AutopilotPose(link, stream_rate_hz=20.0)
            await eventually(lambda: pose.granted_rate_hz["ATTITUDE"] is not None, "the rates to be granted")
            assert pose.granted_rate_hz == {"LOCAL_POSITION_NED": 20.0, "ATTITUDE": 20.0}
            assert rover.intervals_s[mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED] == pytest.approx(0.05)
            assert rover.intervals_s[mavlink.MAVLINK_MSG_ID_ATTITUDE] == pytest.approx(0.05)
            await eventually(lambda: pose.latest() is not None, "a pose")
            sample = pose.latest()
            assert sample is not None
            assert sample.pose.x_m == pytest.approx(initial.x_m, abs=1e-5)
            assert sample.pose.y_m == pytest.approx(initial.y_m, abs=1e-5)
            assert sample.pose.theta_rad == pytest.approx(initial.theta_rad, abs=1e-5)
            assert sample.source == "autopilot"
            # Measured on our clock: never in the future, and not long ago (a guard, not a timing check).
            assert sample.measured_monotonic_s <= time.monotonic()
            assert time.monotonic() - sample.measured_monotonic_s < 2.0
            # The EKF report that says "ready" may come a little after the first pose.
            await eventually(lambda: pose.fault() is None, "a ready EKF")

    run(main())


def test_an_acked_but_capped_rate_is_measured_and_asked_for_again_at_what_arrives(
        caplog: pytest.LogCaptureFixture) -> None:
    """As the real Rover 4.6 does: 50 Hz is ACCEPTED and 0.8 x SCHED_LOOP_RATE (here 20 Hz) arrives."""
    async def main() -> None:
        async with vehicle_and_link(sched_loop_rate_hz=25.0, accept_capped_rates=True) as (rover, link):
            pose = AutopilotPose(link, stream_rate_hz=50.0, rate_measure_s=1.0, min_stream_rate_hz=2.0)
            await eventually(lambda: pose.measured_rate_hz["ATTITUDE"] is not None, "a measured rate")
            measured = pose.measured_rate_hz["LOCAL_POSITION_NED"]
            assert measured is not None and 2.0 < measured < 0.9 * 50.0
            granted = pose.granted_rate_hz["LOCAL_POSITION_NED"]
            assert granted is not None and granted <= measured  # no longer believes 50 Hz
            assert pose.fault() is None
            interval_results = [r for c, r in rover.commands if c == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL]
            assert mavlink.MAV_RESULT_DENIED not in interval_results

    with caplog.at_level(logging.INFO, logger="drivers.ardupilot"):
        run(main())
    assert any("granted at 50.0 Hz but arrives at" in r.message for r in caplog.records)
    assert any("LOCAL_POSITION_NED arrives at" in r.message and "asked 50.0 Hz" in r.message for r in caplog.records)


def test_a_measured_rate_below_the_minimum_is_a_permanent_fault_naming_it() -> None:
    async def main() -> None:
        async with vehicle_and_link(sched_loop_rate_hz=25.0, accept_capped_rates=True) as (_, link):
            pose = AutopilotPose(link, stream_rate_hz=50.0, rate_measure_s=1.0, min_stream_rate_hz=30.0)
            await eventually(lambda: pose.fault() is not None and pose.fault().permanent,  # type: ignore[union-attr]
                             "the rate fault")
            fault = pose.fault()
            assert fault is not None and "below the minimum of 30 Hz" in fault.cause
            assert "mavlink.min_stream_rate_hz" in fault.cause

    run(main())


def test_a_refused_rate_steps_down_and_reports_the_granted_one(caplog: pytest.LogCaptureFixture) -> None:
    async def main() -> None:
        async with vehicle_and_link(sched_loop_rate_hz=50.0) as (rover, link):
            pose = AutopilotPose(link, stream_rate_hz=100.0)
            await eventually(lambda: pose.granted_rate_hz["ATTITUDE"] is not None, "the rates to be granted")
            assert pose.granted_rate_hz == {"LOCAL_POSITION_NED": 40.0, "ATTITUDE": 40.0}
            assert rover.intervals_s[mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED] == pytest.approx(0.025)
            interval_results = [r for c, r in rover.commands if c == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL]
            assert mavlink.MAV_RESULT_DENIED in interval_results

    with caplog.at_level(logging.WARNING, logger="drivers.ardupilot"):
        run(main())
    assert any("refused" in r.message and "granted 40.0 Hz" in r.message for r in caplog.records)


class RawAutopilot(asyncio.DatagramProtocol):
    """Hand-made LOCAL_POSITION_NED/ATTITUDE with chosen time_boot_ms, from a given system id."""

    def __init__(self, sysid: int = 1) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.DatagramTransport, transport)

    def send(self, msg: Any) -> None:
        assert self.transport is not None
        self.transport.sendto(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256

    def position(self, t_ms: int, x: float, y: float, vx: float = 0.0, vy: float = 0.0) -> None:
        self.send(self.mav.local_position_ned_encode(t_ms, x, y, 0.0, vx, vy, 0.0))

    def attitude(self, t_ms: int, yaw: float, yawspeed: float = 0.0) -> None:
        self.send(self.mav.attitude_encode(t_ms, 0.0, 0.0, yaw, 0.0, 0.0, yawspeed))


async def raw_autopilot(link: MavlinkLink, sysid: int = 1) -> RawAutopilot:
    address = link.local_address()
    assert address is not None
    _, peer = await asyncio.get_running_loop().create_datagram_endpoint(
        lambda: RawAutopilot(sysid), remote_addr=address)
    # The link takes traffic only from the address of the vehicle's first autopilot HEARTBEAT.
    peer.send(peer.mav.heartbeat_encode(mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                        0, 0, mavlink.MAV_STATE_STANDBY))
    await eventually(lambda: link.peer_address is not None, "the link to bind")
    return peer


def test_pose_pairs_position_with_the_nearest_attitude() -> None:
    async def main() -> None:
        async with running_link("udpin:127.0.0.1:0") as link:
            pose = AutopilotPose(link, stream_rate_hz=20.0, max_pair_skew_s=0.1)
            ap = await raw_autopilot(link)
            ap.attitude(1000, yaw=0.10, yawspeed=1.0)
            ap.attitude(1040, yaw=0.90, yawspeed=-2.0)   # nearer in time to the position below
            ap.position(1030, x=1.0, y=2.0, vx=0.0, vy=2.0)
            await eventually(lambda: pose.latest() is not None, "a pose")
            first = pose.latest()
            assert first is not None
            # Heading from the nearest attitude (1040), moved back 10 ms with its yaw rate.
            expected_yaw = 0.90 + (-2.0) * (1030 - 1040) / 1000.0
            assert first.pose.theta_rad == pytest.approx(expected_yaw, abs=1e-6)
            assert first.twist.w_radps == pytest.approx(-2.0)
            # Forward speed: the NED velocity (0, 2) rotated into the body.
            assert first.twist.v_mps == pytest.approx(2.0 * math.sin(expected_yaw), abs=1e-6)
            assert (first.pose.x_m, first.pose.y_m) == (1.0, 2.0)
            # A position newer than every attitude waits for the next attitude.
            ap.position(1080, x=1.5, y=2.0)
            await asyncio.sleep(0.2)
            assert pose.latest() is first
            ap.attitude(1085, yaw=0.20)
            await eventually(lambda: pose.latest() is not first, "the second pose")
            second = pose.latest()
            assert second is not None and second.pose.x_m == 1.5
            # Both on one clock mapping: their times differ by exactly the autopilot's.
            assert second.measured_monotonic_s - first.measured_monotonic_s == pytest.approx(0.050, abs=0.02)
            # Too far apart to pair: dropped, not guessed.
            ap.position(1300, x=9.0, y=9.0)
            ap.attitude(1500, yaw=0.0)
            await asyncio.sleep(0.2)
            assert pose.latest() is second
            assert pose.counters()["unpaired"] == 1

    run(main())


def test_each_new_pose_is_announced_once_and_nothing_else_is() -> None:
    async def main() -> None:
        async with running_link("udpin:127.0.0.1:0") as link:
            pose = AutopilotPose(link, stream_rate_hz=20.0, max_pair_skew_s=0.1)
            announced: list[object] = []
            pose.on_new_sample(lambda: announced.append(pose.latest()))
            ap = await raw_autopilot(link)
            ap.attitude(1000, yaw=0.10)
            ap.position(1000, x=1.0, y=2.0)
            await eventually(lambda: pose.latest() is not None, "a pose")
            assert announced == [pose.latest()]
            ap.position(1080, x=1.5, y=2.0)  # waits for its attitude: not a pose yet
            await asyncio.sleep(0.2)
            assert len(announced) == 1
            ap.attitude(1085, yaw=0.20)
            await eventually(lambda: len(announced) == 2, "the second pose announced")
            assert announced[1] is pose.latest() and announced[1] is not announced[0]
            ap.position(1300, x=9.0, y=9.0)  # unpaired: dropped, so not announced
            ap.attitude(1500, yaw=0.0)
            await asyncio.sleep(0.2)
            assert len(announced) == 2

    run(main())


def test_clock_offset_is_the_smallest_delay_seen() -> None:
    async def main() -> None:
        async with running_link("udpin:127.0.0.1:0") as link:
            pose = AutopilotPose(link)
            ap = await raw_autopilot(link)
            start = time.monotonic()
            ap.attitude(5000, yaw=0.0)
            await eventually(lambda: pose.clock_offset_s is not None, "an offset")
            first = pose.clock_offset_s
            assert first is not None
            # An offset maps autopilot time to a receive time that has already happened.
            assert start - 5.0 <= first <= time.monotonic() - 5.0
            ap.attitude(5100, yaw=0.0)  # the same clock, sent 100 ms "late" in autopilot time
            await asyncio.sleep(0.2)
            assert pose.clock_offset_s is not None and pose.clock_offset_s <= first

    run(main())


def test_autopilot_reboot_is_a_fault_until_the_pose_is_fresh_and_the_ekf_ready() -> None:
    async def main() -> None:
        async with vehicle_and_link(startup_delay_s=0.3) as (rover, link):
            pose = AutopilotPose(link, stream_rate_hz=20.0, ekf_status_rate_hz=10.0)
            await eventually(lambda: pose.latest() is not None and pose.fault() is None, "a trusted pose")
            # An autopilot boots for a while before it talks: its first time_boot_ms is not 0,
            # but it is well below the last one before the reboot.
            await eventually(lambda: rover.time_boot_ms() > 2500, "some uptime")
            rover.reboot(startup_delay_s=1.0)
            await eventually(lambda: pose.fault() is not None, "the reboot fault")
            fault = pose.fault()
            assert fault is not None and "autopilot rebooted" in fault.cause
            assert pose.latest() is None
            assert not rover.ready
            await eventually(lambda: rover.ready, "the vehicle to be ready again")
            await eventually(lambda: pose.fault() is None, "the pose to be trusted again")
            assert pose.latest() is not None
            assert pose.counters()["reboots"] == 1
            # The streams were asked for again after the reboot reset them.
            assert pose.counters()["rate_requests"] >= 2
            assert rover.intervals_s[mavlink.MAVLINK_MSG_ID_ATTITUDE] == pytest.approx(0.05)

    run(main())


def test_a_fast_reboot_is_seen_from_the_clock_falling_behind() -> None:
    async def main() -> None:
        # The hand-made autopilot falls silent for a second: not a lost link here.
        async with running_link("udpin:127.0.0.1:0", link_lost_s=5.0) as link:
            pose = AutopilotPose(link, reboot_clock_jump_s=0.5)
            ap = await raw_autopilot(link)
            ap.position(1000, 0.0, 0.0)
            ap.attitude(1000, 0.0)
            await eventually(lambda: pose.latest() is not None, "a pose")
            await asyncio.sleep(1.0)
            # Rebooted and up again for 0.2 s: its time_boot_ms (1200) is past the last one (1000).
            ap.position(1200, 0.0, 0.0)
            await eventually(lambda: pose.fault() is not None, "the reboot fault")
            fault = pose.fault()
            assert fault is not None and "fell" in fault.cause and "behind" in fault.cause
            ap.attitude(1205, 0.0)
            ap.position(1250, 0.0, 0.0)
            ap.attitude(1250, 0.0)
            await eventually(lambda: pose.fault() is None, "the fresh pose")  # no EKF report ever: pose suffices

    run(main())


def test_a_rogue_vehicle_on_the_same_socket_is_never_the_pose() -> None:
    async def main() -> None:
        async with vehicle_and_link(initial_pose=Pose2D(0.0, 0.0, 0.0)) as (_, link):
            address = link.local_address()
            assert address is not None
            rogue_options = VehicleSimOptions(endpoint=f"udpout:127.0.0.1:{address[1]}", system_id=2,
                                              startup_delay_s=0.0, default_stream_rate_hz=25.0,
                                              initial_pose=Pose2D(50.0, 50.0, 3.0))
            async with SimulatedRover(rogue_options) as rogue:
                pose = AutopilotPose(link, stream_rate_hz=20.0)
                seen: list[Pose2D] = []
                link.subscribe("LOCAL_POSITION_NED", lambda m, t: seen.append(Pose2D(m.x, m.y, 0.0)))
                end = time.monotonic() + 1.5
                while time.monotonic() < end:
                    sample = pose.latest()
                    if sample is not None:
                        assert abs(sample.pose.x_m) < 1e-3 and abs(sample.pose.y_m) < 1e-3
                        assert abs(sample.pose.theta_rad) < 1e-3
                    await asyncio.sleep(0.01)
                assert pose.counters()["poses"] >= 10
                assert all(abs(p.x_m) < 1e-3 for p in seen)
                assert rogue.sent["LOCAL_POSITION_NED"] >= 10  # it was talking all along
                # From another address: dropped unread, whatever system it claims.
                assert link.counters()["rx_other_address"] >= 10
                assert rogue.received["COMMAND_LONG"] == 0     # and was never asked anything

    run(main())


# --- Guided velocity -----------------------------------------------------------------------

def test_guided_and_arm_when_configured_then_targets_move_the_rover() -> None:
    async def main() -> None:
        async with vehicle_and_link(startup_delay_s=0.5, wp_speed_mps=1.5) as (rover, link):
            actuator = GuidedVelocity(link, set_guided_and_arm=True, hold_on_stop=True)
            assert actuator.fault() is not None  # nothing heard yet
            await asyncio.wait_for(actuator.wait_available(), GUARD_S)
            assert rover.ready
            assert actuator.origin is not None
            await actuator.arm()
            assert (rover.mode, rover.armed) == (MODE_GUIDED, True)
            await stream(actuator, 1.0, 0.0, 1.0)
            assert rover.plant.pose.x_m > 0.5          # drove north, heading 0
            assert abs(rover.plant.pose.y_m) < 1e-6
            await stream(actuator, -1.0, 0.0, 0.6)       # negative vx reverses
            assert rover.plant.ground_twist.v_mps < 0.0
            await stream(actuator, 0.0, 0.5, 0.5)        # yaw rate: clockwise from above in NED
            assert rover.plant.pose.theta_rad > 0.1
            assert actuator.fault() is None
            await actuator.disarm()
            assert rover.mode == MODE_HOLD
            await asyncio.sleep(0.1)
            assert rover.plant.ground_twist.v_mps == 0.0
            assert actuator.fault() is None  # our own HOLD is not a takeover
            assert actuator.counters()["targets_sent"] > 20

    run(main())


def test_arm_refused_by_the_autopilot_is_an_operation_error() -> None:
    async def main() -> None:
        async with vehicle_and_link(startup_delay_s=60.0) as (rover, link):
            actuator = GuidedVelocity(link, set_guided_and_arm=True, command_timeout_s=0.5)
            await eventually(lambda: actuator.monitor.heartbeat_monotonic_s is not None, "a heartbeat")
            with pytest.raises(DriverOperationError, match=r"set GUIDED: MAV_RESULT_FAILED.*requires position"):
                await actuator.arm()
            assert not rover.armed

    run(main())


def test_without_the_flag_arm_waits_for_a_pilot() -> None:
    async def main() -> None:
        async with vehicle_and_link() as (rover, link):
            actuator = GuidedVelocity(link, set_guided_and_arm=False)
            await asyncio.wait_for(actuator.wait_available(), GUARD_S)
            arming = asyncio.create_task(actuator.arm())
            await asyncio.sleep(0.5)
            assert not arming.done()
            assert rover.mode != MODE_GUIDED and not rover.armed  # we did not touch it
            actuator.send(drive(1.0, 0.0))                       # not ours to command yet
            assert actuator.counters()["targets_suppressed"] == 1
            rover.pilot_set_mode(MODE_GUIDED)
            rover.armed = True
            await asyncio.wait_for(arming, GUARD_S)
            assert actuator.fault() is None

    run(main())


def test_pilot_switching_to_hold_is_a_takeover_fault() -> None:
    async def main() -> None:
        async with vehicle_and_link() as (rover, link):
            actuator = GuidedVelocity(link, set_guided_and_arm=True)
            await asyncio.wait_for(actuator.wait_available(), GUARD_S)
            await actuator.arm()
            await stream(actuator, 0.5, 0.0, 0.3)
            rover.pilot_set_mode(MODE_HOLD)
            await eventually(lambda: actuator.fault() is not None, "the takeover fault")
            fault = actuator.fault()
            assert fault is not None and fault.takeover and "mode HOLD" in fault.cause
            sent = rover.received["SET_POSITION_TARGET_LOCAL_NED"]
            await stream(actuator, 0.5, 0.0, 0.3)
            assert actuator.fault() == fault              # still the pilot's
            rover.pilot_set_mode(MODE_GUIDED)             # control handed back: the takeover is over...
            await eventually(lambda: actuator.fault() is None, "the takeover to end")
            await stream(actuator, 0.5, 0.0, 0.3)         # ...but nothing goes out until we arm again
            assert rover.received["SET_POSITION_TARGET_LOCAL_NED"] == sent
            assert actuator.counters()["targets_suppressed"] > 0
            await actuator.arm()
            await stream(actuator, 0.5, 0.0, 0.3)
            assert rover.received["SET_POSITION_TARGET_LOCAL_NED"] > sent
            assert actuator.fault() is None

    run(main())


def test_pilot_disarming_is_a_takeover_fault() -> None:
    async def main() -> None:
        async with vehicle_and_link() as (rover, link):
            actuator = GuidedVelocity(link, set_guided_and_arm=True)
            await asyncio.wait_for(actuator.wait_available(), GUARD_S)
            await actuator.arm()
            rover.pilot_disarm()
            await eventually(lambda: actuator.fault() is not None, "the takeover fault")
            fault = actuator.fault()
            assert fault is not None and fault.takeover and "disarmed" in fault.cause

    run(main())


def test_heartbeat_lost_is_a_fault_named_as_the_lost_link() -> None:
    async def main() -> None:
        async with vehicle_and_link() as (rover, link):
            actuator = GuidedVelocity(link, set_guided_and_arm=True, heartbeat_timeout_s=1.0)
            await asyncio.wait_for(actuator.wait_available(), GUARD_S)
            await actuator.arm()
            assert actuator.fault() is None
            rover.set_link_lost(True)
            await eventually(lambda: actuator.fault() is not None, "the heartbeat fault")
            fault = actuator.fault()
            # Everything stopped, not only the heartbeat: the link is named, with its endpoint.
            assert fault is not None and not fault.takeover
            assert "MAVLink link lost: nothing valid from system 1" in fault.cause and "udpin:" in fault.cause
            await actuator.disarm()  # on a dead link: best effort, no exception
            rover.set_link_lost(False)
            await eventually(lambda: actuator.fault() is None, "the heartbeat to come back")

    run(main())


def test_statustext_is_logged_with_its_severity(caplog: pytest.LogCaptureFixture) -> None:
    async def main() -> None:
        async with vehicle_and_link() as (rover, link):
            actuator = GuidedVelocity(link)
            await eventually(lambda: actuator.monitor.heartbeat_monotonic_s is not None, "a heartbeat")
            rover.statustext(mavlink.MAV_SEVERITY_CRITICAL, "PreArm: Battery below minimum arming voltage")
            rover.statustext(mavlink.MAV_SEVERITY_WARNING, "a long text " + "x" * 60)  # sent in two chunks
            await eventually(lambda: len(actuator.monitor.statustexts) >= 2, "the texts")

    with caplog.at_level(logging.INFO, logger="drivers.ardupilot"):
        run(main())
    said = {r.getMessage(): r.levelno for r in caplog.records if "autopilot says" in r.getMessage()}
    assert said["autopilot says: PreArm: Battery below minimum arming voltage"] == logging.ERROR
    assert said["autopilot says: a long text " + "x" * 60] == logging.WARNING


# --- Missions ------------------------------------------------------------------------------

class RawUploader(asyncio.Protocol):
    """A ground station on its own TCP connection uploading a mission with raw pymavlink."""

    def __init__(self) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.parser = mavlink.MAVLink(None)
        self.messages: asyncio.Queue[Any] = asyncio.Queue()
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.Transport, transport)

    def data_received(self, data: bytes) -> None:
        for msg in self.parser.parse_buffer(data) or ():
            self.messages.put_nowait(msg)

    def send(self, msg: Any) -> None:
        assert self.transport is not None
        self.transport.write(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256

    async def next(self, *types: str) -> Any:
        async with asyncio.timeout(GUARD_S):
            while True:
                msg = await self.messages.get()
                if msg.get_type() in types:
                    return msg

    async def upload(self, points_e7: list[tuple[int, int]]) -> int:
        """Home placeholder + waypoints; returns the MISSION_ACK type."""
        items = [(0, 0), *points_e7]
        self.send(self.mav.mission_count_encode(1, 1, len(items), 0))
        while True:
            msg = await self.next("MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK")
            if msg.get_type() == "MISSION_ACK":
                return int(msg.type)
            lat_e7, lon_e7 = items[msg.seq]
            self.send(self.mav.mission_item_int_encode(
                1, 1, msg.seq, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_CMD_NAV_WAYPOINT,
                0, 1, 0, 0, 0, 0, lat_e7, lon_e7, 0.0, 0))


def _local_to_e7(origin: GeoOrigin, north_m: float, east_m: float) -> tuple[int, int]:
    """The test's own flat-earth inverse (spherical, R = 6378137 m), independent of the code under test."""
    radius_m = 6378137.0
    lat_deg = origin.lat_deg + math.degrees(north_m / radius_m)
    mean_lat = math.radians(0.5 * (lat_deg + origin.lat_deg))
    lon_deg = origin.lon_deg + math.degrees(east_m / (radius_m * math.cos(mean_lat)))
    return round(lat_deg * 1e7), round(lon_deg * 1e7)


def test_uploaded_mission_downloads_to_the_same_local_polyline_despite_a_lost_request() -> None:
    async def main() -> None:
        options = VehicleSimOptions(endpoint="tcpin:127.0.0.1:0", startup_delay_s=0.2)
        async with SimulatedRover(options) as rover:
            host, port = rover.local_address()
            await eventually(lambda: rover.origin_e7 is not None, "the origin")
            _, uploader = await asyncio.get_running_loop().create_connection(RawUploader, host, port)
            origin = GeoOrigin(*cast(tuple[int, int, int], rover.origin_e7), source="test")
            local = [(20.0, 0.0), (20.0, 15.5), (-3.25, 15.5), (0.0, 0.0)]
            result = await uploader.upload([_local_to_e7(origin, n, e) for n, e in local])
            assert result == mavlink.MAV_MISSION_ACCEPTED
            async with running_link(f"tcp:{host}:{port}") as link:
                rover.drop_incoming("MISSION_REQUEST_INT", 1)   # the first request is lost
                items = await download_mission(link, timeout_s=0.3, retries=3)
                assert [i.seq for i in items] == [0, 1, 2, 3, 4]
                assert rover.received["MISSION_REQUEST_INT"] == 5  # the lost one does not count as received
                downloaded_origin = await read_origin(link)
                assert downloaded_origin.source == "GPS_GLOBAL_ORIGIN"
                assert (downloaded_origin.lat_e7, downloaded_origin.lon_e7) == origin_e7_pair(rover)
                polyline = await mission_to_local_polyline(link, items)
            assert len(polyline) == len(local)
            for (x_m, y_m), (north_m, east_m) in zip(polyline, local, strict=True):
                assert x_m == pytest.approx(north_m, abs=0.03)
                assert y_m == pytest.approx(east_m, abs=0.03)
            assert uploader.transport is not None
            uploader.transport.close()

    run(main())


def origin_e7_pair(rover: SimulatedRover) -> tuple[int, int]:
    assert rover.origin_e7 is not None
    return rover.origin_e7[0], rover.origin_e7[1]


def test_read_origin_falls_back_to_home_position() -> None:
    async def main() -> None:
        async with vehicle_and_link() as (rover, link):
            await eventually(lambda: rover.home_e7 is not None, "home")
            rover.origin_e7 = None  # an autopilot that answers for home only
            origin = await read_origin(link, timeout_s=0.3, retries=1)
            assert origin.source == "HOME_POSITION"
            assert rover.home_e7 is not None and (origin.lat_e7, origin.lon_e7) == rover.home_e7[:2]

    run(main())


def test_polyline_skips_home_and_non_waypoints_with_a_log_line(caplog: pytest.LogCaptureFixture) -> None:
    origin = GeoOrigin(-353632610, 1491652300, 584000, "test")

    def item(seq: int, command: int, frame: int = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
             x: int = -353632610, y: int = 1491652300) -> MissionItem:
        return MissionItem(seq, frame, command, 0, 1, 0.0, 0.0, 0.0, 0.0, x, y, 0.0)

    items = [
        item(0, mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_FRAME_GLOBAL),
        item(1, mavlink.MAV_CMD_NAV_WAYPOINT, x=-353632610 + 898),         # ~10 m north
        item(2, mavlink.MAV_CMD_DO_CHANGE_SPEED, x=0, y=0),
        item(3, mavlink.MAV_CMD_NAV_SPLINE_WAYPOINT),
        item(4, mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_FRAME_LOCAL_NED),
        item(5, mavlink.MAV_CMD_NAV_WAYPOINT, x=0, y=0),
        item(6, mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_FRAME_GLOBAL_INT, y=1491652300 + 1100),
    ]
    with caplog.at_level(logging.INFO, logger="drivers.ardupilot"):
        polyline = waypoints_to_local(items, origin)
    assert len(polyline) == 2
    assert polyline[0] == pytest.approx((9.9964, 0.0), abs=1e-3)
    assert polyline[1][0] == 0.0 and polyline[1][1] == pytest.approx(10.0, abs=0.05)
    lines = {r.getMessage(): r.levelno for r in caplog.records}
    assert lines["mission: skipped 1 item(s): home position (seq 0)"] == logging.INFO
    assert lines["mission: skipped 1 item(s): MAV_CMD_DO_CHANGE_SPEED"] == logging.INFO
    assert lines["mission: skipped 1 item(s): MAV_CMD_NAV_SPLINE_WAYPOINT"] == logging.WARNING
    assert lines["mission: skipped 1 item(s): NAV_WAYPOINT in frame MAV_FRAME_LOCAL_NED"] == logging.WARNING
    assert lines["mission: skipped 1 item(s): NAV_WAYPOINT at latitude 0, longitude 0"] == logging.WARNING


# --- After a reboot: mission and origin read again and compared ------------------------------

@pytest.mark.parametrize("change", ["nothing", "origin", "mission", "origin, take_new"])
def test_after_a_reboot_mission_and_origin_are_compared_and_a_change_is_refused(change: str) -> None:
    from drivers.ardupilot.mission import StartFrame
    from sim.mavlink_vehicle import MissionWaypoint, offset_location_e7

    async def main() -> None:
        lat_e7, lon_e7 = VehicleSimOptions().origin_e7
        mission = (MissionWaypoint(*offset_location_e7(lat_e7, lon_e7, 5.0, 0.0)),)
        async with vehicle_and_link(mission=mission) as (rover, link):
            frame = StartFrame(link, timeout_s=0.5, retries=4, take_new=change.endswith("take_new"))
            pose = AutopilotPose(link, stream_rate_hz=10.0, after_reboot=frame.changes, rate_measure_s=0.5,
                                 min_stream_rate_hz=1.0)
            await eventually(lambda: pose.latest() is not None and pose.fault() is None, "a trusted pose")
            frame.remember(await read_origin(link), await download_mission(link))
            if change.startswith("origin"):
                rover.plant.pose = Pose2D(3.0, 4.0, 0.0)  # the new EKF origin will be here, 5 m away
            elif change == "mission":
                rover.mission[1].x += 1000  # about 11 m north
            rover.reboot(startup_delay_s=0.3)
            await eventually(lambda: pose.counters()["reboots"] == 1, "the reboot to be seen")
            if change in ("nothing", "origin, take_new"):
                await eventually(lambda: pose.fault() is None and pose.latest() is not None,
                                 "the pose trusted again", timeout_s=GUARD_S)
                if change == "origin, take_new":
                    assert frame.origin is not None and frame.origin == await read_origin(link)  # the new one
                return
            await eventually(lambda: pose.fault() is not None and pose.fault().permanent,  # type: ignore[union-attr]
                             "the refusal")
            fault = pose.fault()
            assert fault is not None
            if change == "origin":
                assert "its origin moved 5.00 m" in fault.cause, fault.cause
            else:
                assert "its mission changed (item 1 was" in fault.cause, fault.cause
            await asyncio.sleep(0.5)  # fresh poses keep coming: the refusal stays
            assert pose.fault() is fault

    run(main())
