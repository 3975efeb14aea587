"""The simulated vehicle against ArduPilot Rover's facts, spoken to with raw pymavlink over loopback.

None of the daemon's drivers are used here: a ground station is a plain asyncio
socket with a pymavlink encoder and parser, so that what works against the
simulator is what works against ArduPilot.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import signal
import socket
import sys
import time
from collections.abc import AsyncIterator, Callable, Coroutine
from pathlib import Path
from typing import Any, cast

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from service.tracking.types import Pose2D
from sim.mavlink_vehicle import (
    MODE_AUTO,
    MODE_GUIDED,
    MODE_HOLD,
    MODE_MANUAL,
    FaultSpec,
    SimulatedRover,
    VehicleSimOptions,
    add_arguments,
    load_mission_file,
    offset_location_e7,
    options_from_args,
)

GUARD_S = 10.0
#: Forward speed + yaw rate as Rover reads it: position, vz, acceleration, yaw ignored.
MASK_SPEED_YAW_RATE = 0b0000_0101_1110_0111
VY_IGNORE = 1 << 4
AX_IGNORE, AY_IGNORE, AZ_IGNORE = 1 << 6, 1 << 7, 1 << 8


def run(coro: Coroutine[Any, Any, Any], timeout_s: float = 60.0) -> Any:
    return asyncio.run(asyncio.wait_for(coro, timeout_s))


class RawGcs(asyncio.Protocol, asyncio.DatagramProtocol):
    """A ground station: raw pymavlink on a TCP or UDP socket."""

    def __init__(self, sysid: int = 255, compid: int = 190) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.parser = mavlink.MAVLink(None)
        self.messages: list[Any] = []
        self.arrived = asyncio.Event()
        self.transport: Any = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport

    def data_received(self, data: bytes) -> None:
        self._take(data)

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self._take(data)

    def _take(self, data: bytes) -> None:
        self.messages.extend(self.parser.parse_buffer(data) or ())
        self.arrived.set()

    def send(self, msg: Any) -> None:
        data = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        if self.transport.get_extra_info("socket").type == socket.SOCK_DGRAM:
            self.transport.sendto(data)
        else:
            self.transport.write(data)

    def mark(self) -> int:
        return len(self.messages)

    async def wait_for(self, msg_type: str, predicate: Callable[[Any], bool] = lambda m: True,
                       after: int = 0, timeout_s: float = GUARD_S) -> Any:
        async with asyncio.timeout(timeout_s):
            while True:
                for msg in self.messages[after:]:
                    if msg.get_type() == msg_type and predicate(msg):
                        return msg
                self.arrived.clear()
                await self.arrived.wait()

    def texts(self, after: int = 0) -> list[str]:
        """STATUSTEXTs as sent, long ones joined from their chunks (same ``id``)."""
        texts: list[str] = []
        chunks: dict[int, list[str]] = {}
        for msg in self.of_type("STATUSTEXT", after):
            if not msg.id:
                texts.append(msg.text)
                continue
            chunks.setdefault(msg.id, []).append(msg.text)
            if len(msg.text) < 50:
                texts.append("".join(chunks.pop(msg.id)))
        return texts

    def of_type(self, msg_type: str, after: int = 0) -> list[Any]:
        return [m for m in self.messages[after:] if m.get_type() == msg_type]

    async def command(self, command: int, *params: float, target: int = 1) -> int:
        values = [float(p) for p in params] + [0.0] * (7 - len(params))
        start = self.mark()
        self.send(self.mav.command_long_encode(target, 1, command, 0, *values))
        ack = await self.wait_for("COMMAND_ACK", lambda m: m.command == command, after=start)
        assert (ack.target_system, ack.target_component) == (self.mav.srcSystem, self.mav.srcComponent)
        return int(ack.result)

    def target(self, vx: float, yaw_rate: float, mask: int = MASK_SPEED_YAW_RATE, vy: float = 0.0,
               frame: int = mavlink.MAV_FRAME_BODY_NED) -> None:
        self.send(self.mav.set_position_target_local_ned_encode(
            0, 1, 1, frame, mask, 0, 0, 0, vx, vy, 0, 0, 0, 0, 0, yaw_rate))


@contextlib.asynccontextmanager
async def rover_and_gcs(**options: Any) -> AsyncIterator[tuple[SimulatedRover, RawGcs]]:
    options.setdefault("startup_delay_s", 0.3)
    options.setdefault("endpoint", "tcpin:127.0.0.1:0")
    options.setdefault("default_stream_rate_hz", 5.0)  # the 1 Hz default is checked on its own
    async with SimulatedRover(VehicleSimOptions(**options)) as rover:
        host, port = rover.local_address()
        _, gcs = await asyncio.get_running_loop().create_connection(RawGcs, host, port)
        try:
            yield rover, gcs
        finally:
            gcs.transport.close()


async def until_ready(rover: SimulatedRover, gcs: RawGcs) -> None:
    await gcs.wait_for("SYS_STATUS", lambda m: m.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK)


async def guided_and_armed(rover: SimulatedRover, gcs: RawGcs) -> None:
    await until_ready(rover, gcs)
    assert await gcs.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                             MODE_GUIDED) == mavlink.MAV_RESULT_ACCEPTED
    assert await gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED


async def hold_targets(gcs: RawGcs, duration_s: float, vx: float, yaw_rate: float, **kwargs: Any) -> None:
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        gcs.target(vx, yaw_rate, **kwargs)
        await asyncio.sleep(0.05)


# --- Defaults ------------------------------------------------------------------------------

def test_defaults_are_ardupilot_rovers() -> None:
    options = VehicleSimOptions()
    assert options.guided_timeout_s == 3.0           # GUID_TIMEOUT
    assert options.sched_loop_rate_hz == 50.0        # SCHED_LOOP_RATE
    assert options.default_stream_rate_hz == 1.0     # SRn_* = 1 Hz
    assert (options.system_id, options.component_id) == (1, 1)
    assert options.endpoint == "tcpin:127.0.0.1:5760"


# --- Heartbeat, streams, readiness ---------------------------------------------------------

def test_heartbeat_and_streams_before_and_after_the_ekf_is_ready() -> None:
    async def main() -> None:
        async with rover_and_gcs(startup_delay_s=0.6, default_stream_rate_hz=1.0) as (rover, gcs):
            heartbeat = await gcs.wait_for("HEARTBEAT")
            assert (heartbeat.get_srcSystem(), heartbeat.get_srcComponent()) == (1, 1)
            assert heartbeat.type == mavlink.MAV_TYPE_GROUND_ROVER
            assert heartbeat.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
            assert heartbeat.custom_mode == MODE_MANUAL
            assert heartbeat.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            assert not heartbeat.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            await gcs.wait_for("ATTITUDE")
            status = await gcs.wait_for("SYS_STATUS")
            assert status.onboard_control_sensors_present & mavlink.MAV_SYS_STATUS_PREARM_CHECK
            assert not status.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK
            ekf = await gcs.wait_for("EKF_STATUS_REPORT")
            assert not ekf.flags & mavlink.EKF_POS_HORIZ_REL
            assert gcs.of_type("LOCAL_POSITION_NED") == []  # no position before the EKF has one
            await until_ready(rover, gcs)
            ekf = await gcs.wait_for("EKF_STATUS_REPORT", lambda m: m.flags & mavlink.EKF_POS_HORIZ_REL)
            assert not ekf.flags & (mavlink.EKF_CONST_POS_MODE | mavlink.EKF_UNINITIALIZED)
            origin = await gcs.wait_for("GPS_GLOBAL_ORIGIN")
            assert (origin.latitude, origin.longitude) == VehicleSimOptions().origin_e7
            position = await gcs.wait_for("LOCAL_POSITION_NED")
            attitude = await gcs.wait_for("ATTITUDE", lambda m: m.time_boot_ms >= position.time_boot_ms)
            assert attitude.time_boot_ms == position.time_boot_ms  # sent together from one loop
            # Streams at 1 Hz by default (judged by the schedule, not a stopwatch).
            assert rover.intervals_s[mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED] == 1.0

    run(main())


def test_message_intervals_are_capped_at_80_percent_of_the_loop_rate() -> None:
    async def main() -> None:
        async with rover_and_gcs(sched_loop_rate_hz=50.0) as (rover, gcs):
            await gcs.wait_for("HEARTBEAT")
            lpn = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
            interval = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
            assert await gcs.command(interval, lpn, 25_000) == mavlink.MAV_RESULT_ACCEPTED     # 40 Hz
            assert rover.intervals_s[lpn] == 0.025
            start = gcs.mark()
            assert await gcs.command(interval, lpn, 24_390) == mavlink.MAV_RESULT_DENIED       # 41 Hz
            await gcs.wait_for("STATUSTEXT", after=start)
            await asyncio.sleep(0.1)
            assert "Requested rate for message ID 32 too fast. Increase SCHED_LOOP_RATE" in gcs.texts(start)
            assert rover.intervals_s[lpn] == 0.025                                           # unchanged
            assert await gcs.command(interval, lpn, -1) == mavlink.MAV_RESULT_ACCEPTED         # off
            assert rover.intervals_s[lpn] is None
            assert await gcs.command(interval, lpn, 0) == mavlink.MAV_RESULT_ACCEPTED          # default
            assert rover.intervals_s[lpn] == 1.0 / rover.options.default_stream_rate_hz
            assert await gcs.command(interval, 9999, 100_000) == mavlink.MAV_RESULT_FAILED     # unknown id
            assert await gcs.command(interval, lpn, 100_000, 2) == mavlink.MAV_RESULT_DENIED   # an instance

    run(main())


def test_a_faster_loop_allows_faster_streams() -> None:
    async def main() -> None:
        async with rover_and_gcs(sched_loop_rate_hz=100.0) as (rover, gcs):
            await gcs.wait_for("HEARTBEAT")
            att = mavlink.MAVLINK_MSG_ID_ATTITUDE
            interval = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
            # ArduPilot counts whole milliseconds: 12.5 ms is 12 ms, under 12.5 ms (80% of 100 Hz).
            assert await gcs.command(interval, att, 12_500) == mavlink.MAV_RESULT_DENIED
            assert await gcs.command(interval, att, 13_000) == mavlink.MAV_RESULT_ACCEPTED
            assert rover.intervals_s[att] == 0.013
            start = gcs.mark()
            await asyncio.sleep(0.5)
            assert len(gcs.of_type("ATTITUDE", start)) >= 3  # it does stream (a loose guard, not a rate check)

    run(main())


# --- Modes and arming ----------------------------------------------------------------------

def test_mode_and_arming_rules() -> None:
    async def main() -> None:
        async with rover_and_gcs(startup_delay_s=0.5) as (rover, gcs):
            await gcs.wait_for("HEARTBEAT")
            set_mode = mavlink.MAV_CMD_DO_SET_MODE
            custom = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            arm = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
            start = gcs.mark()
            assert await gcs.command(arm, 1) == mavlink.MAV_RESULT_FAILED          # EKF not ready
            prearm = await gcs.wait_for("STATUSTEXT", lambda m: m.text.startswith("PreArm"), after=start)
            assert prearm.severity == mavlink.MAV_SEVERITY_CRITICAL
            assert await gcs.command(set_mode, custom, MODE_GUIDED) == mavlink.MAV_RESULT_FAILED  # needs position
            assert await gcs.command(set_mode, custom, MODE_HOLD) == mavlink.MAV_RESULT_ACCEPTED
            assert await gcs.command(set_mode, 0, MODE_HOLD) == mavlink.MAV_RESULT_UNSUPPORTED    # no custom flag
            assert await gcs.command(set_mode, custom, 99) == mavlink.MAV_RESULT_FAILED
            await until_ready(rover, gcs)
            for mode in (MODE_AUTO, MODE_MANUAL, MODE_GUIDED):
                assert await gcs.command(set_mode, custom, mode) == mavlink.MAV_RESULT_ACCEPTED
            start = gcs.mark()
            await gcs.wait_for("HEARTBEAT", lambda m: m.custom_mode == MODE_GUIDED, after=start)
            assert await gcs.command(arm, 1) == mavlink.MAV_RESULT_ACCEPTED
            beat = await gcs.wait_for("HEARTBEAT", lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            assert beat.custom_mode == MODE_GUIDED
            assert await gcs.command(arm, 0) == mavlink.MAV_RESULT_ACCEPTED
            assert not rover.armed
            # A command for another system is not ours to answer.
            start = gcs.mark()
            gcs.send(gcs.mav.command_long_encode(7, 1, arm, 0, 1, 0, 0, 0, 0, 0, 0))
            await asyncio.sleep(0.2)
            assert gcs.of_type("COMMAND_ACK", start) == []
            assert await gcs.command(mavlink.MAV_CMD_DO_FLIGHTTERMINATION, 1) == mavlink.MAV_RESULT_UNSUPPORTED

    run(main())


# --- Guided targets ------------------------------------------------------------------------

def test_speed_and_yaw_rate_targets_drive_capped_by_wp_speed() -> None:
    async def main() -> None:
        async with rover_and_gcs(wp_speed_mps=1.0) as (rover, gcs):
            await guided_and_armed(rover, gcs)
            await hold_targets(gcs, 0.6, vx=5.0, yaw_rate=0.0)
            assert rover.plant.ground_twist.v_mps == pytest.approx(1.0)   # WP_SPEED
            start = gcs.mark()
            position = await gcs.wait_for("LOCAL_POSITION_NED", after=start)
            assert position.vx == pytest.approx(1.0, abs=1e-3) and position.x > 0.3
            await hold_targets(gcs, 0.4, vx=-0.5, yaw_rate=0.3)
            twist = rover.plant.ground_twist
            assert twist.v_mps == pytest.approx(-0.5) and twist.w_radps == pytest.approx(0.3)
            await hold_targets(gcs, 0.2, vx=0.0, yaw_rate=100.0)
            assert rover.plant.ground_twist.w_radps == pytest.approx(math.radians(120.0))  # turn rate cap

    run(main())


def test_ignoring_vy_means_ignoring_the_velocity_as_rover_does() -> None:
    async def main() -> None:
        async with rover_and_gcs() as (rover, gcs):
            await guided_and_armed(rover, gcs)
            await hold_targets(gcs, 0.4, vx=1.0, yaw_rate=0.2, mask=MASK_SPEED_YAW_RATE | VY_IGNORE)
            twist = rover.plant.ground_twist
            assert twist.v_mps == 0.0 and twist.w_radps == pytest.approx(0.2)  # turns on the spot

    run(main())


def test_a_target_without_acceleration_ignored_is_refused_with_a_statustext() -> None:
    async def main() -> None:
        async with rover_and_gcs() as (rover, gcs):
            await guided_and_armed(rover, gcs)
            start = gcs.mark()
            await hold_targets(gcs, 0.3, vx=1.0, yaw_rate=0.0,
                               mask=MASK_SPEED_YAW_RATE & ~(AX_IGNORE | AY_IGNORE | AZ_IGNORE))
            await gcs.wait_for("STATUSTEXT", after=start)
            await asyncio.sleep(0.1)
            # 62 characters: MAVLink 2 sends it in two chunks, as ArduPilot does.
            assert "Ignoring SET_POSITION_TARGET_LOCAL_NED; set ACC_IGNORE in mask" in gcs.texts(start)
            assert rover.plant.ground_twist.v_mps == 0.0

    run(main())


def test_targets_are_ignored_unless_guided_and_armed() -> None:
    async def main() -> None:
        async with rover_and_gcs() as (rover, gcs):
            await until_ready(rover, gcs)
            await hold_targets(gcs, 0.3, vx=1.0, yaw_rate=0.0)                 # MANUAL
            assert rover.plant.pose == Pose2D(0.0, 0.0, 0.0)
            assert await gcs.command(mavlink.MAV_CMD_DO_SET_MODE, 1, MODE_GUIDED) == mavlink.MAV_RESULT_ACCEPTED
            await hold_targets(gcs, 0.3, vx=1.0, yaw_rate=0.0)                 # GUIDED, disarmed
            assert rover.plant.pose == Pose2D(0.0, 0.0, 0.0)
            await hold_targets(gcs, 0.3, vx=1.0, yaw_rate=0.0, frame=mavlink.MAV_FRAME_GLOBAL_INT)
            assert rover.plant.pose == Pose2D(0.0, 0.0, 0.0)

    run(main())


def test_no_target_for_the_guided_timeout_stops_the_rover() -> None:
    async def main() -> None:
        async with rover_and_gcs(guided_timeout_s=0.5) as (rover, gcs):
            await guided_and_armed(rover, gcs)
            await hold_targets(gcs, 0.3, vx=1.0, yaw_rate=0.0)
            assert rover.plant.ground_twist.v_mps == pytest.approx(1.0)
            start = gcs.mark()
            text = await gcs.wait_for("STATUSTEXT", lambda m: "target not received" in m.text, after=start)
            assert text.text == "target not received last 0.5 secs, stopping"
            assert text.severity == mavlink.MAV_SEVERITY_WARNING
            await asyncio.sleep(0.1)
            assert rover.plant.ground_twist.v_mps == 0.0

    run(main())


# --- Missions, origin and home -------------------------------------------------------------

def test_mission_upload_then_download_with_raw_pymavlink() -> None:
    async def main() -> None:
        async with rover_and_gcs() as (rover, gcs):
            await until_ready(rover, gcs)
            assert rover.home_e7 is not None
            points = [(-353600000, 1491600000), (-353610000, 1491610000)]
            items = [(0, 0), *points]  # item 0 is home: the vehicle keeps its own
            start = gcs.mark()
            gcs.send(gcs.mav.mission_count_encode(1, 1, len(items), 0))
            first = await gcs.wait_for("MISSION_REQUEST", after=start)
            assert first.seq == 0
            # Not answered: the vehicle asks again after about a second.
            again = await gcs.wait_for("MISSION_REQUEST", after=gcs.messages.index(first) + 1)
            assert again.seq == 0
            def has_seq(seq: int) -> Callable[[Any], bool]:
                return lambda m: bool(m.seq == seq)

            for seq, (lat_e7, lon_e7) in enumerate(items):
                if seq:
                    await gcs.wait_for("MISSION_REQUEST", has_seq(seq), after=start)
                gcs.send(gcs.mav.mission_item_int_encode(1, 1, seq, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                                         mavlink.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0,
                                                         lat_e7, lon_e7, 5.0, 0))
            ack = await gcs.wait_for("MISSION_ACK", after=start)
            assert ack.type == mavlink.MAV_MISSION_ACCEPTED
            assert (ack.target_system, ack.target_component) == (255, 190)
            start = gcs.mark()
            gcs.send(gcs.mav.mission_request_list_encode(1, 1, 0))
            count = await gcs.wait_for("MISSION_COUNT", after=start)
            assert count.count == 3
            downloaded = []
            for seq in range(count.count):
                gcs.send(gcs.mav.mission_request_int_encode(1, 1, seq, 0))
                downloaded.append(await gcs.wait_for("MISSION_ITEM_INT", has_seq(seq), after=start))
            assert (downloaded[0].x, downloaded[0].y) == rover.home_e7[:2]
            assert [(m.x, m.y) for m in downloaded[1:]] == points
            assert all(m.command == mavlink.MAV_CMD_NAV_WAYPOINT for m in downloaded)
            gcs.send(gcs.mav.mission_request_encode(1, 1, 1, 0))          # the float form too
            item = await gcs.wait_for("MISSION_ITEM", after=start)
            assert item.x == pytest.approx(points[0][0] * 1e-7)
            gcs.send(gcs.mav.mission_request_int_encode(1, 1, 7, 0))      # past the end
            nack = await gcs.wait_for("MISSION_ACK", after=start)
            assert nack.type == mavlink.MAV_MISSION_INVALID_SEQUENCE

    run(main())


def test_origin_and_home_on_request_and_settable() -> None:
    async def main() -> None:
        async with rover_and_gcs(startup_delay_s=0.5) as (rover, gcs):
            await gcs.wait_for("HEARTBEAT")
            request = mavlink.MAV_CMD_REQUEST_MESSAGE
            assert await gcs.command(request, mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN) == mavlink.MAV_RESULT_FAILED
            await until_ready(rover, gcs)
            start = gcs.mark()
            assert await gcs.command(request, mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN) == mavlink.MAV_RESULT_ACCEPTED
            origin = await gcs.wait_for("GPS_GLOBAL_ORIGIN", after=start)
            assert (origin.latitude, origin.longitude) == VehicleSimOptions().origin_e7
            assert await gcs.command(mavlink.MAV_CMD_GET_HOME_POSITION) == mavlink.MAV_RESULT_ACCEPTED
            home = await gcs.wait_for("HOME_POSITION", after=start)
            assert (home.latitude, home.longitude) == (origin.latitude, origin.longitude)
            start = gcs.mark()
            assert await gcs.command(mavlink.MAV_CMD_DO_SET_HOME, 0, 0, 0, 0, -35.0, 149.0, 600.0) \
                == mavlink.MAV_RESULT_ACCEPTED
            home = await gcs.wait_for("HOME_POSITION", after=start)
            assert (home.latitude, home.longitude, home.altitude) == (-350000000, 1490000000, 600000)

    run(main())


def test_set_gps_global_origin_before_the_ekf_has_one() -> None:
    async def main() -> None:
        async with rover_and_gcs(startup_delay_s=0.5, initial_pose=Pose2D(10.0, 0.0, 0.0)) as (rover, gcs):
            await gcs.wait_for("HEARTBEAT")
            lat_e7, lon_e7 = VehicleSimOptions().origin_e7
            new_lat_e7, new_lon_e7 = offset_location_e7(lat_e7, lon_e7, 4.0, 0.0)
            start = gcs.mark()
            gcs.send(gcs.mav.set_gps_global_origin_encode(1, new_lat_e7, new_lon_e7, 1000, 0))
            origin = await gcs.wait_for("GPS_GLOBAL_ORIGIN", after=start)
            assert (origin.latitude, origin.longitude) == (new_lat_e7, new_lon_e7)
            await until_ready(rover, gcs)
            position = await gcs.wait_for("LOCAL_POSITION_NED", after=start)
            assert position.x == pytest.approx(6.0, abs=0.02)  # 10 m from the old origin, 4 m beyond the new

    run(main())


# --- Faults --------------------------------------------------------------------------------

def test_link_loss_makes_it_silent_and_deaf() -> None:
    async def main() -> None:
        async with SimulatedRover(VehicleSimOptions(endpoint="udpin:127.0.0.1:0", startup_delay_s=0.0)) as rover:
            host, port = rover.local_address()
            _, gcs = await asyncio.get_running_loop().create_datagram_endpoint(RawGcs, remote_addr=(host, port))
            gcs.send(gcs.mav.heartbeat_encode(6, 8, 0, 0, 4))  # udpin answers whoever spoke last
            await gcs.wait_for("HEARTBEAT")
            rover.set_link_lost(True)
            await asyncio.sleep(0.1)
            start = gcs.mark()
            gcs.send(gcs.mav.command_long_encode(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, MODE_HOLD, 0, 0, 0, 0, 0))
            await asyncio.sleep(1.2)
            assert gcs.messages[start:] == []
            assert rover.mode == MODE_MANUAL
            rover.set_link_lost(False)
            await gcs.wait_for("HEARTBEAT", after=start)
            gcs.transport.close()

    run(main())


def test_reboot_restarts_time_boot_and_resets_the_state() -> None:
    async def main() -> None:
        async with rover_and_gcs() as (rover, gcs):
            await guided_and_armed(rover, gcs)
            assert await gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE,
                                     50_000) == mavlink.MAV_RESULT_ACCEPTED
            await hold_targets(gcs, 0.6, vx=1.0, yaw_rate=0.0)
            before = (await gcs.wait_for("ATTITUDE", after=gcs.mark())).time_boot_ms
            rover.reboot()
            start = gcs.mark()
            after = await gcs.wait_for("ATTITUDE", after=start)
            assert after.time_boot_ms < before
            beat = await gcs.wait_for("HEARTBEAT", after=start)
            assert beat.custom_mode == MODE_MANUAL and not beat.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            assert rover.intervals_s[mavlink.MAVLINK_MSG_ID_ATTITUDE] == 1.0 / rover.options.default_stream_rate_hz
            # A fresh EKF: its origin is where the rover stands now, so the local position restarts near 0.
            await until_ready(rover, gcs)
            position = await gcs.wait_for("LOCAL_POSITION_NED", after=start)
            assert abs(position.x) < 0.02 and rover.plant.pose.x_m > 0.5

    run(main())


def test_scheduled_faults_pilot_hold_and_pose_streams_stopping() -> None:
    async def main() -> None:
        faults = (FaultSpec("posestop", 0.2, 0.5), FaultSpec("hold", 0.9))
        async with rover_and_gcs(faults=faults, startup_delay_s=0.0) as (rover, gcs):
            await asyncio.sleep(0.3)
            assert not rover.pose_streams_on
            start = gcs.mark()
            await asyncio.sleep(0.3)
            assert gcs.of_type("ATTITUDE", start) == [] and gcs.of_type("LOCAL_POSITION_NED", start) == []
            assert gcs.of_type("HEARTBEAT", start) or await gcs.wait_for("HEARTBEAT", after=start)
            await gcs.wait_for("HEARTBEAT", lambda m: m.custom_mode == MODE_HOLD, after=start)
            assert rover.pose_streams_on

    run(main())


# --- Options, the mission file and the command line ----------------------------------------

def test_fault_specs_parse_and_complain() -> None:
    assert FaultSpec.parse("hold@12") == FaultSpec("hold", 12.0, None)
    assert FaultSpec.parse("linkloss@10:5") == FaultSpec("linkloss", 10.0, 5.0)
    with pytest.raises(ValueError, match="KIND one of"):
        FaultSpec.parse("explode@3")
    with pytest.raises(ValueError, match="KIND@SECONDS"):
        FaultSpec.parse("hold")


def test_mission_file_in_local_or_global_waypoints(tmp_path: Path) -> None:
    path = tmp_path / "mission.yaml"
    path.write_text("waypoints:\n  - {x_m: 10.0, y_m: 0.0}\n  - {lat_deg: -35.36, lon_deg: 149.17, alt_m: 2}\n")
    waypoints = load_mission_file(path, -35.363261, 149.165230)
    assert waypoints[0].lat_e7 == round(-35.363261e7 + 10.0 / 0.011131884502145034)
    assert waypoints[0].lon_e7 == 1491652300
    assert (waypoints[1].lat_e7, waypoints[1].lon_e7, waypoints[1].alt_m) == (-353600000, 1491700000, 2.0)
    path.write_text("- {x_m: 1.0}\n")
    with pytest.raises(ValueError, match=r"waypoint 0: missing y_m"):
        load_mission_file(path, 0.0, 0.0)
    path.write_text("- [1, 2]\n")
    with pytest.raises(ValueError, match="waypoint 0: expected a mapping"):
        load_mission_file(path, 0.0, 0.0)


def test_options_from_the_command_line(tmp_path: Path) -> None:
    mission = tmp_path / "m.yaml"
    mission.write_text("- {x_m: 5, y_m: 5}\n")
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--mavlink", "udpout:127.0.0.1:14550", "--sysid", "3", "--wp-speed", "1.2",
                              "--sched-loop-rate", "100", "--startup-delay", "2", "--yaw-deg", "90",
                              "--mission", str(mission), "--fault", "hold@12", "--fault", "linkloss@3:1"])
    options = options_from_args(args)
    assert options.endpoint == "udpout:127.0.0.1:14550" and options.system_id == 3
    assert options.wp_speed_mps == 1.2 and options.sched_loop_rate_hz == 100.0
    assert options.initial_pose.theta_rad == pytest.approx(math.pi / 2)
    assert len(options.mission) == 1
    assert options.faults == (FaultSpec("hold", 12.0), FaultSpec("linkloss", 3.0, 1.0))
    with pytest.raises(ValueError, match="wp_speed_mps"):
        options_from_args(parser.parse_args(["--wp-speed", "0"]))
    with pytest.raises(ValueError, match="expected udpin:HOST:PORT"):
        options_from_args(parser.parse_args(["--endpoint", "tcp:localhost"]))


def test_runs_as_its_own_process() -> None:
    async def main() -> None:
        loop = asyncio.get_running_loop()
        _, gcs = await loop.create_datagram_endpoint(RawGcs, local_addr=("127.0.0.1", 0))
        port = cast(asyncio.DatagramTransport, gcs.transport).get_extra_info("sockname")[1]
        process = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "service.cli", "sim", "--mavlink", f"udpout:127.0.0.1:{port}",
            "--startup-delay", "0", "--log-level", "WARNING")
        try:
            heartbeat = await gcs.wait_for("HEARTBEAT", timeout_s=30.0)
            assert heartbeat.type == mavlink.MAV_TYPE_GROUND_ROVER
        finally:
            process.send_signal(signal.SIGTERM)
            code = await asyncio.wait_for(process.wait(), 30.0)
            gcs.transport.close()
        assert code == 0

    run(main())


def test_a_port_in_use_is_a_clear_error() -> None:
    async def main() -> None:
        with socket.socket() as taken:
            taken.bind(("127.0.0.1", 0))
            taken.listen()
            rover = SimulatedRover(VehicleSimOptions(endpoint=f"tcpin:127.0.0.1:{taken.getsockname()[1]}"))
            with pytest.raises(OSError, match="cannot open tcpin"):
                await rover.open()

    run(main())
