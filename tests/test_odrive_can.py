"""The ODrive CAN driver against the simulated ODrive rover, both on python-can's virtual bus in-process.

Timeouts here are guards only (the machine is shared); every check is about behaviour.
Each test gets its own virtual channel, so tests cannot hear each other.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import time
import uuid
from collections.abc import AsyncIterator, Callable, Coroutine
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import can
import pytest

from drivers.interfaces import DriverInitError, DriverTimeoutError
from drivers.odrive import (
    WATCHDOG_TIMER_EXPIRED,
    AxisConfig,
    AxisState,
    OdriveCanLink,
    OdriveWheels,
    WheelOdometry,
    arbitration_id,
)
from service.tracking.kinematics import wheel_speeds_from_twist
from service.tracking.types import DriveCommand, Pose2D, Twist2D, WheelSpeeds
from sim.odrive import (
    CONTROL_MODE_VELOCITY,
    ERROR_DRV_FAULT,
    OdriveSimOptions,
    SimulatedOdriveRover,
    parse_fault,
)
from sim.plant import PlantParams

DBC_PATH = Path(__file__).resolve().parent.parent / "config" / "odrive_cansimple.dbc"
GUARD_S = 10.0
WHEEL_RADIUS_M = 0.1
TRACK_WIDTH_M = 0.5


DEFAULT_LEFT = AxisConfig(node_id=2, direction=-1)
DEFAULT_RIGHT = AxisConfig(node_id=7, direction=1)


def run(coro: Coroutine[Any, Any, None]) -> None:
    asyncio.run(asyncio.wait_for(coro, 60.0))


@dataclass
class Rig:
    rover: SimulatedOdriveRover
    link: OdriveCanLink
    wheels: OdriveWheels
    odometry: WheelOdometry
    channel: str
    taps: list[tuple[str, dict[str, Any]]] = field(default_factory=list)


@contextlib.asynccontextmanager
async def rig(
    *,
    gear_ratio: float = 3.0,
    left: AxisConfig = DEFAULT_LEFT,
    right: AxisConfig = DEFAULT_RIGHT,
    heartbeat_timeout_s: float = 0.4,
    sim: OdriveSimOptions | None = None,
    before_start: Callable[[SimulatedOdriveRover], None] | None = None,
) -> AsyncIterator[Rig]:
    """A simulated rover and the driver on one fresh virtual channel, both receiving."""
    channel = f"odrive-{uuid.uuid4().hex}"
    options = replace(
        sim or OdriveSimOptions(),
        can_interface="virtual",
        can_channel=channel,
        left_node_id=left.node_id,
        right_node_id=right.node_id,
        left_direction=left.direction,
        right_direction=right.direction,
        gear_ratio=gear_ratio,
    )
    taps: list[tuple[str, dict[str, Any]]] = []
    rover = SimulatedOdriveRover(options)
    link = OdriveCanLink(interface="virtual", channel=channel, bitrate=None, dbc_path=DBC_PATH, left=left,
                         right=right, gear_ratio=gear_ratio, heartbeat_timeout_s=heartbeat_timeout_s,
                         tap=lambda topic, record: taps.append((topic, record)))
    wheels = OdriveWheels(link, arm_timeout_s=5.0)
    odometry = WheelOdometry(link, wheel_radius_m=options.plant.wheel_radius_m,
                             track_width_m=options.plant.track_width_m, initial_pose=options.initial_pose)
    if before_start is not None:
        before_start(rover)
    async with rover, link:
        tasks = [asyncio.create_task(rover.run()), asyncio.create_task(link.run())]
        try:
            yield Rig(rover, link, wheels, odometry, channel, taps)
        finally:
            for task in tasks:
                task.cancel()
            results = await asyncio.gather(*tasks, return_exceptions=True)
            for result in results:
                if not isinstance(result, asyncio.CancelledError):
                    raise AssertionError(f"a receive task ended on its own: {result!r}")


async def wait_until(predicate: Callable[[], bool], what: str, timeout_s: float = GUARD_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for: {what}")
        await asyncio.sleep(0.01)


async def drive(wheels: OdriveWheels, left_radps: float, right_radps: float, duration_s: float) -> None:
    command = DriveCommand(Twist2D(0.0, 0.0), WheelSpeeds(left_radps, right_radps))
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        wheels.send(command)
        await asyncio.sleep(0.02)


async def armed(r: Rig) -> None:
    await asyncio.wait_for(r.wheels.wait_available(), GUARD_S)
    await r.wheels.arm()


def test_wait_available_then_arm_is_confirmed_by_heartbeats() -> None:
    async def scenario() -> None:
        async with rig() as r:
            await asyncio.wait_for(r.wheels.wait_available(), GUARD_S)
            assert r.link.axis("left").axis_state == AxisState.IDLE
            assert not r.wheels.armed
            await r.wheels.arm()
            assert r.wheels.armed
            for side in ("left", "right"):
                assert r.link.axis(side).axis_state == AxisState.CLOSED_LOOP_CONTROL
                assert r.rover.axis_state(side) == (AxisState.CLOSED_LOOP_CONTROL, 0)
                assert r.rover._axes[side].control_mode == CONTROL_MODE_VELOCITY
            assert r.wheels.fault() is None
            await r.wheels.disarm()
            await wait_until(lambda: r.rover.axis_state("left")[0] == AxisState.IDLE, "left axis idle")
            assert r.rover.axis_state("right")[0] == AxisState.IDLE
            assert r.wheels.fault() is None

    run(scenario())


def test_commanded_wheel_speeds_move_the_plant_and_come_back_as_feedback() -> None:
    async def scenario() -> None:
        async with rig() as r:
            await armed(r)
            await drive(r.wheels, 4.0, -2.5, 0.3)
            speeds = r.rover.plant.wheel_speeds
            assert speeds.left_radps == pytest.approx(4.0, rel=1e-5)
            assert speeds.right_radps == pytest.approx(-2.5, rel=1e-5)
            feedback = r.wheels.feedback()
            assert feedback is not None
            assert feedback.speeds.left_radps == pytest.approx(4.0, rel=1e-5)
            assert feedback.speeds.right_radps == pytest.approx(-2.5, rel=1e-5)
            assert feedback.left_pos_rad is not None and feedback.left_pos_rad > 0.5
            assert feedback.right_pos_rad is not None and feedback.right_pos_rad < -0.3
            await r.wheels.disarm()
            await wait_until(lambda: r.rover.plant.wheel_speeds.left_radps == 0.0, "wheels stopped after disarm")

    run(scenario())


def test_commands_are_dropped_until_armed() -> None:
    async def scenario() -> None:
        async with rig() as r:
            await asyncio.wait_for(r.wheels.wait_available(), GUARD_S)
            tx_before = r.link.counters()["tx"]
            r.wheels.send(DriveCommand(Twist2D(1.0, 0.0), WheelSpeeds(10.0, 10.0)))
            assert r.link.counters()["tx"] == tx_before
            assert r.link.counters()["commands_while_disarmed"] == 1

    run(scenario())


def test_odometry_follows_the_true_pose() -> None:
    """With an exact encoder, odometry matches the plant to 1 mm and 1 mrad after a curved drive."""

    async def scenario() -> None:
        start = Pose2D(1.0, -2.0, 0.3)
        async with rig(sim=OdriveSimOptions(initial_pose=start)) as r:
            await asyncio.wait_for(r.wheels.wait_available(), GUARD_S)
            await wait_until(lambda: r.odometry.latest() is not None, "first pose")
            first = r.odometry.latest()
            assert first is not None and first.pose == start
            await r.wheels.arm()
            for v_mps, w_radps, duration_s in ((0.6, 0.0, 0.4), (0.5, 0.8, 0.6), (0.3, -1.2, 0.4)):
                w = wheel_speeds_from_twist(v_mps, w_radps, WHEEL_RADIUS_M, TRACK_WIDTH_M)
                await drive(r.wheels, w.left_radps, w.right_radps, duration_s)
            sample = r.odometry.latest()
            assert sample is not None
            assert sample.twist.v_mps == pytest.approx(0.3, abs=1e-4)
            assert sample.twist.w_radps == pytest.approx(-1.2, abs=1e-4)
            await drive(r.wheels, 0.0, 0.0, 0.1)
            await wait_until(lambda: r.rover.plant.wheel_speeds == WheelSpeeds(0.0, 0.0), "plant stopped")
            stamp = r.link.counters()["encoder_estimates"]
            await wait_until(lambda: r.link.counters()["encoder_estimates"] >= stamp + 4, "fresh estimates")
            true_pose = r.rover.plant.pose
            pose = r.odometry.latest()
            assert pose is not None
            assert math.hypot(true_pose.x_m - start.x_m, true_pose.y_m - start.y_m) > 0.3
            assert pose.pose.x_m == pytest.approx(true_pose.x_m, abs=1e-3)
            assert pose.pose.y_m == pytest.approx(true_pose.y_m, abs=1e-3)
            assert pose.pose.theta_rad == pytest.approx(true_pose.theta_rad, abs=1e-3)
            assert pose.measured_monotonic_s <= time.monotonic()
            assert pose.source == "wheel_odometry"

    run(scenario())


def test_a_faster_left_wheel_turns_the_rover_to_its_right() -> None:
    async def scenario() -> None:
        async with rig() as r:
            await armed(r)
            await drive(r.wheels, 6.0, 3.0, 0.4)
            sample = r.odometry.latest()
            assert sample is not None
            assert sample.twist.w_radps > 0.0
            assert sample.pose.theta_rad > 0.0
            assert sample.pose.y_m > 0.0  # heading from north towards east

    run(scenario())


def test_latest_is_none_until_both_wheels_have_reported() -> None:
    async def scenario() -> None:
        async with rig(before_start=lambda rover: rover.faults.inject_silent("right")) as r:
            await wait_until(lambda: r.link.counters()["encoder_estimates"] >= 10, "left estimates")
            assert r.link.axis("left").wheel_pos_rad is not None
            assert r.odometry.latest() is None
            assert r.wheels.feedback() is None
            r.rover.faults.inject_silent("right", silent=False)
            await wait_until(lambda: r.odometry.latest() is not None, "pose once both wheels report")

    run(scenario())


def test_a_silent_node_is_a_heartbeat_fault_naming_it() -> None:
    async def scenario() -> None:
        async with rig(heartbeat_timeout_s=0.3) as r:
            await armed(r)
            await drive(r.wheels, 2.0, 2.0, 0.2)
            assert r.wheels.fault() is None
            r.rover.faults.inject_silent("right")
            command = DriveCommand(Twist2D(0.0, 0.0), WheelSpeeds(2.0, 2.0))
            deadline = time.monotonic() + GUARD_S
            while r.wheels.fault() is None and time.monotonic() < deadline:
                r.wheels.send(command)
                await asyncio.sleep(0.02)
            fault = r.wheels.fault()
            assert fault is not None
            assert "node 7 (right)" in fault.cause and "no heartbeat" in fault.cause
            assert not fault.takeover
            # The real axis, hearing nothing either, is disarmed by its own watchdog.
            await wait_until(lambda: r.rover.axis_state("right")[0] == AxisState.IDLE, "right axis watchdog")

    run(scenario())


def test_arm_times_out_naming_a_node_that_is_not_heard() -> None:
    async def scenario() -> None:
        async with rig(before_start=lambda rover: rover.faults.inject_silent("left")) as r:
            r.wheels = OdriveWheels(r.link, arm_timeout_s=0.5)
            with pytest.raises(DriverTimeoutError, match=r"node 2 \(left\)"):
                await r.wheels.arm()
            assert not r.wheels.armed

    run(scenario())


def test_an_axis_fault_is_reported_with_node_and_error_bits_then_rearm_clears_it() -> None:
    async def scenario() -> None:
        async with rig() as r:
            await armed(r)
            r.rover.faults.inject_axis_fault("left", ERROR_DRV_FAULT)
            await wait_until(lambda: r.wheels.fault() is not None, "axis fault reported")
            fault = r.wheels.fault()
            assert fault is not None
            assert "node 2 (left)" in fault.cause
            assert "0x00000020" in fault.cause and "DRV_FAULT" in fault.cause
            # The driver asked for Get_Error (RTR) and has the disarm reason too.
            await wait_until(lambda: r.link.axis("left").disarm_reason == ERROR_DRV_FAULT, "disarm reason")
            assert "disarm reason 0x00000020" in (r.wheels.fault() or fault).cause
            await r.wheels.arm()
            assert r.rover.axis_state("left") == (AxisState.CLOSED_LOOP_CONTROL, 0)
            assert r.wheels.fault() is None

    run(scenario())


def test_arm_refuses_an_axis_whose_error_does_not_clear() -> None:
    from drivers.interfaces import DriverOperationError

    async def scenario() -> None:
        async with rig() as r:
            await asyncio.wait_for(r.wheels.wait_available(), GUARD_S)
            r.rover.faults.inject_axis_fault("right", ERROR_DRV_FAULT, persistent=True)
            await wait_until(lambda: r.link.axis("right").axis_error != 0, "error seen")
            with pytest.raises(DriverOperationError, match=r"node 7 \(right\).*0x00000020.*DRV_FAULT"):
                await r.wheels.arm()
            assert not r.wheels.armed
            assert r.rover.axis_state("left")[0] == AxisState.IDLE

    run(scenario())


def test_watchdog_idles_the_axes_when_commands_stop_and_the_driver_reports_it() -> None:
    async def scenario() -> None:
        async with rig(sim=OdriveSimOptions(watchdog_timeout_s=0.2)) as r:
            await armed(r)
            await drive(r.wheels, 3.0, 3.0, 0.3)
            assert r.wheels.fault() is None
            # Stop sending: the axes' watchdog fires.
            await wait_until(lambda: r.wheels.fault() is not None, "watchdog fault")
            fault = r.wheels.fault()
            assert fault is not None
            assert "WATCHDOG_TIMER_EXPIRED" in fault.cause and "0x01000000" in fault.cause
            for side in ("left", "right"):
                state, error = r.rover.axis_state(side)
                assert state == AxisState.IDLE and error & WATCHDOG_TIMER_EXPIRED
            await wait_until(lambda: r.rover.plant.wheel_speeds == WheelSpeeds(0.0, 0.0), "wheels coast to 0")

    run(scenario())


def test_an_axis_that_leaves_closed_loop_without_error_is_a_fault() -> None:
    async def scenario() -> None:
        async with rig() as r:
            await armed(r)
            r.rover.faults.inject_idle("right")
            deadline = time.monotonic() + GUARD_S
            while r.wheels.fault() is None and time.monotonic() < deadline:
                r.wheels.send(DriveCommand(Twist2D(0.0, 0.0), WheelSpeeds(1.0, 1.0)))
                await asyncio.sleep(0.02)
            fault = r.wheels.fault()
            assert fault is not None
            assert "node 7 (right) left closed-loop control on its own" in fault.cause
            assert "IDLE" in fault.cause

    run(scenario())


def test_bad_frames_are_counted_and_ignored_while_frames_keep_flowing() -> None:
    async def scenario() -> None:
        async with rig() as r:
            await armed(r)
            w = wheel_speeds_from_twist(0.4, 0.0, WHEEL_RADIUS_M, TRACK_WIDTH_M)
            await drive(r.wheels, w.left_radps, w.right_radps, 0.2)
            sent = r.rover.faults.inject_bad_frames(5)
            assert sent == {"wrong_dlc": 5, "nan": 5, "unknown_cmd": 5, "rogue_node": 5, "error_frame": 5}
            estimates_before = r.link.counters()["encoder_estimates"]
            await drive(r.wheels, w.left_radps, w.right_radps, 0.3)
            counters = r.link.counters()
            assert counters["malformed"] == 5
            assert counters["nonfinite"] == 5
            assert counters["unknown_id"] == 10  # unused command id on our node, and the rogue node
            assert counters["error_frames"] == 5
            assert counters["dispatch_errors"] == 0
            assert counters["encoder_estimates"] > estimates_before + 20
            assert counters["odometry_jumps"] == 0
            assert r.wheels.fault() is None
            sample = r.odometry.latest()
            assert sample is not None and sample.twist.v_mps == pytest.approx(0.4, abs=1e-4)
            assert r.odometry.latest() is not None
            errors = [rec for topic, rec in r.taps if topic == "/can/rx" and rec["is_error_frame"]]
            assert errors and errors[0]["signals"]["controller"] == ["rx-warning"]

    run(scenario())


def test_a_physically_impossible_encoder_jump_is_ignored() -> None:
    async def scenario() -> None:
        async with rig() as r:
            await armed(r)
            await drive(r.wheels, 2.0, 2.0, 0.2)
            spoof = can.Bus(interface="virtual", channel=r.channel)
            try:
                message = r.link.codec.message(0x09)
                data = message.encode({"Pos_Estimate": 1.0e4, "Vel_Estimate": 0.0})
                spoof.send(can.Message(arbitration_id=arbitration_id(2, 0x09), data=data, is_extended_id=False))
            finally:
                spoof.shutdown()
            await wait_until(lambda: r.link.counters()["odometry_jumps"] == 1, "jump counted")
            await drive(r.wheels, 0.0, 0.0, 0.2)
            await wait_until(lambda: r.rover.plant.wheel_speeds == WheelSpeeds(0.0, 0.0), "plant stopped")
            await asyncio.sleep(0.1)
            sample = r.odometry.latest()
            assert sample is not None
            assert sample.pose.x_m == pytest.approx(r.rover.plant.pose.x_m, abs=1e-3)
            assert r.link.counters()["odometry_rebaselines"] == 0

    run(scenario())


def test_a_full_transmit_buffer_is_counted_and_survived() -> None:
    """A receiver on the bus that never reads fills its one-frame queue: the virtual
    backend then raises can.CanOperationError from send(), as socketcan does on ENOBUFS."""

    async def scenario() -> None:
        async with rig() as r:
            await armed(r)
            stuck = can.Bus(interface="virtual", channel=r.channel, rx_queue_size=1)
            try:
                await drive(r.wheels, 1.0, 1.0, 0.3)
                counters = r.link.counters()
                assert counters["tx_full"] > 5
                assert counters["tx_error"] == 0
                # Frames still reach the axes (the backend delivers to every queue with room).
                assert r.rover.plant.wheel_speeds.left_radps == pytest.approx(1.0, rel=1e-5)
                assert r.wheels.fault() is None
            finally:
                stuck.shutdown()
            before = r.link.counters()["tx_full"]
            await drive(r.wheels, 1.0, 1.0, 0.1)
            assert r.link.counters()["tx_full"] == before

    run(scenario())


def test_non_finite_commands_are_ignored() -> None:
    async def scenario() -> None:
        async with rig() as r:
            await armed(r)
            tx_before = r.link.counters()["tx"]
            r.wheels.send(DriveCommand(Twist2D(0.0, 0.0), WheelSpeeds(math.nan, 1.0)))
            r.wheels.send(DriveCommand(Twist2D(0.0, 0.0), WheelSpeeds(1.0, math.inf)))
            assert r.link.counters()["nonfinite_commands"] == 2
            assert r.link.counters()["tx"] == tx_before

    run(scenario())


def test_frame_times_come_from_the_frames_not_from_processing() -> None:
    """A heartbeat stamped 2 s ago (a backlog) counts as 2 s old: the axis is not alive."""

    async def scenario() -> None:
        channel = f"odrive-{uuid.uuid4().hex}"
        link = OdriveCanLink(interface="virtual", channel=channel, bitrate=None, dbc_path=DBC_PATH,
                             left=AxisConfig(0, 1), right=AxisConfig(1, -1), gear_ratio=1.0,
                             heartbeat_timeout_s=0.5)
        async with link:
            task = asyncio.create_task(link.run())
            sender = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
            try:
                data = link.codec.message(0x01).encode(
                    {"Axis_Error": 0, "Axis_State": 1, "Procedure_Result": 0, "Trajectory_Done_Flag": 0})
                sender.send(can.Message(timestamp=time.time() - 2.0, arbitration_id=arbitration_id(0, 0x01),
                                        data=data, is_extended_id=False))
                await wait_until(lambda: link.axis("left").heartbeat_count == 1, "heartbeat received")
                heard = link.axis("left").heartbeat_monotonic_s
                assert heard is not None and time.monotonic() - heard > 1.5
                assert not link.axis_alive("left")
                sender.send(can.Message(timestamp=time.time(), arbitration_id=arbitration_id(0, 0x01), data=data,
                                        is_extended_id=False))
                await wait_until(lambda: link.axis("left").heartbeat_count == 2, "second heartbeat")
                assert link.axis_alive("left")
            finally:
                sender.shutdown()
                task.cancel()
                await asyncio.gather(task, return_exceptions=True)

    run(scenario())


def test_foreign_commands_and_remote_frames_are_counted() -> None:
    async def scenario() -> None:
        async with rig() as r:
            await asyncio.wait_for(r.wheels.wait_available(), GUARD_S)
            other_host = can.Bus(interface="virtual", channel=r.channel)
            try:
                data = r.link.codec.message(0x0D).encode({"Input_Vel": 1.0, "Input_Torque_FF": 0.0})
                other_host.send(can.Message(arbitration_id=arbitration_id(2, 0x0D), data=data, is_extended_id=False))
                other_host.send(can.Message(arbitration_id=arbitration_id(7, 0x09), is_remote_frame=True, dlc=8,
                                            is_extended_id=False))
            finally:
                other_host.shutdown()
            await wait_until(lambda: r.link.counters()["foreign_commands"] == 1, "foreign command counted")
            await wait_until(lambda: r.link.counters()["remote_frames"] == 1, "remote frame counted")

    run(scenario())


def test_tap_records_rx_and_tx_as_json() -> None:
    async def scenario() -> None:
        async with rig() as r:
            await armed(r)
            await drive(r.wheels, 1.0, 1.0, 0.1)
            r.rover.faults.inject_bad_frames(1)
            await asyncio.sleep(0.1)
        topics = {topic for topic, _ in r.taps}
        assert topics == {"/can/rx", "/can/tx"}
        for _topic, record in r.taps:
            json.dumps(record, allow_nan=False)
            assert {"t_monotonic_s", "arbitration_id", "dlc", "data_hex", "is_error_frame"} <= record.keys()
        tx_names = {rec.get("name") for topic, rec in r.taps if topic == "/can/tx"}
        assert {"Set_Controller_Mode", "Set_Input_Vel", "Set_Axis_State"} <= tx_names
        state_requests = [rec for topic, rec in r.taps if rec.get("name") == "Set_Axis_State"]
        assert state_requests[0]["signals"] == {"Axis_Requested_State": 8.0}
        assert state_requests[0]["node_id"] in (2, 7)
        heartbeats = [rec for topic, rec in r.taps if topic == "/can/rx" and rec.get("name") == "Heartbeat"]
        assert heartbeats and "Axis_State" in heartbeats[-1]["signals"]
        nan_frames = [rec for topic, rec in r.taps if rec.get("name") == "Get_Encoder_Estimates"
                      and rec["signals"]["Pos_Estimate"] is None]
        assert len(nan_frames) == 1

    run(scenario())


def test_open_failures_are_init_errors_and_close_is_idempotent(tmp_path: Path) -> None:
    async def scenario() -> None:
        kwargs: dict[str, Any] = dict(interface="virtual", channel="x", bitrate=None, left=AxisConfig(0, 1),
                                      right=AxisConfig(1, -1), gear_ratio=1.0, heartbeat_timeout_s=0.3)
        missing = OdriveCanLink(dbc_path=tmp_path / "none.dbc", **kwargs)
        with pytest.raises(DriverInitError, match=r"none\.dbc"):
            await missing.open()
        await missing.close()
        await missing.close()
        bad_interface = OdriveCanLink(dbc_path=DBC_PATH, **{**kwargs, "interface": "no-such-interface"})
        with pytest.raises(DriverInitError, match="no-such-interface"):
            await bad_interface.open()
        await bad_interface.close()
        link = OdriveCanLink(dbc_path=DBC_PATH, **kwargs)
        async with link:
            assert link.is_open
        await link.close()
        assert not link.is_open

    run(scenario())


def test_disarm_never_raises_on_a_closed_link() -> None:
    async def scenario() -> None:
        async with rig() as r:
            await armed(r)
        await r.wheels.disarm()
        assert not r.wheels.armed
        assert r.link.counters()["tx_error"] >= 4

    run(scenario())


def test_configuration_errors_name_the_value() -> None:
    with pytest.raises(ValueError, match="direction"):
        AxisConfig(node_id=1, direction=0)
    with pytest.raises(ValueError, match="node_id"):
        AxisConfig(node_id=64, direction=1)
    with pytest.raises(ValueError, match="share node id 3"):
        OdriveCanLink(interface="virtual", channel="x", bitrate=None, dbc_path=DBC_PATH, left=AxisConfig(3, 1),
                      right=AxisConfig(3, -1), gear_ratio=1.0, heartbeat_timeout_s=0.3)
    with pytest.raises(ValueError, match="gear_ratio"):
        OdriveCanLink(interface="virtual", channel="x", bitrate=None, dbc_path=DBC_PATH, left=AxisConfig(3, 1),
                      right=AxisConfig(4, -1), gear_ratio=0.0, heartbeat_timeout_s=0.3)


def test_fault_specs_parse_and_bad_ones_say_why() -> None:
    assert parse_fault("axis-left@5.0") == parse_fault("axis-left@5")
    spec = parse_fault("bad-frames:20@1.5")
    assert (spec.kind, spec.side, spec.count, spec.at_s) == ("bad-frames", None, 20, 1.5)
    assert parse_fault("silent-right@0").side == "right"
    with pytest.raises(ValueError, match="side"):
        parse_fault("stall-middle@1")
    with pytest.raises(ValueError, match="seconds"):
        parse_fault("axis-left@soon")
    with pytest.raises(ValueError, match="KIND"):
        parse_fault("axis-left")


def test_scheduled_faults_fire_from_the_options() -> None:
    async def scenario() -> None:
        options = OdriveSimOptions(faults=(parse_fault("stall-left@0.05"),), plant=PlantParams())
        async with rig(sim=options) as r:
            await wait_until(lambda: r.rover.plant.stalled_left, "stall injected on schedule")

    run(scenario())


def test_receive_filters_pass_exactly_the_ids_the_link_uses() -> None:
    """The link's can_filters (applied by the kernel on socketcan), checked by python-can's filtering."""
    link = OdriveCanLink(interface="virtual", channel="x", bitrate=None, dbc_path=DBC_PATH, left=AxisConfig(2, 1),
                         right=AxisConfig(7, -1), gear_ratio=1.0, heartbeat_timeout_s=0.3)
    channel = f"filters-{uuid.uuid4().hex}"
    sender = can.Bus(interface="virtual", channel=channel)
    receiver = can.Bus(interface="virtual", channel=channel, can_filters=link.can_filters)
    try:
        used = {0x01, 0x03, 0x09, 0x07, 0x0B, 0x0D, 0x18}
        for node_id in (2, 7, 3, 0x3E):
            for cmd_id in range(32):
                sender.send(can.Message(arbitration_id=arbitration_id(node_id, cmd_id), data=bytes(8),
                                        is_extended_id=False))
        sender.send(can.Message(arbitration_id=arbitration_id(2, 0x01), data=bytes(8), is_extended_id=True))
        passed = set()
        while (msg := receiver.recv(0.2)) is not None:
            passed.add(msg.arbitration_id)
        assert passed == {arbitration_id(node, cmd) for node in (2, 7) for cmd in used}
    finally:
        sender.shutdown()
        receiver.shutdown()


def test_a_rebooted_axis_is_a_fault_and_odometry_declares_the_pose_lost_instead_of_re_basing() -> None:
    async def scenario() -> None:
        async with rig(heartbeat_timeout_s=1.0) as r:
            await armed(r)
            await drive(r.wheels, 3.0, 3.0, 0.3)
            r.rover.faults.inject_reboot("left", boot_s=0.6)
            deadline = time.monotonic() + GUARD_S
            while (r.odometry.fault() is None or r.wheels.fault() is None) and time.monotonic() < deadline:
                r.wheels.send(DriveCommand(Twist2D(0.0, 0.0), WheelSpeeds(3.0, 3.0)))
                await asyncio.sleep(0.02)
            fault = r.wheels.fault()
            assert fault is not None and "node 2 (left) left closed-loop control" in fault.cause
            lost = r.odometry.fault()
            assert lost is not None and "pose lost" in lost.cause and "left wheel" in lost.cause, lost
            assert r.link.counters()["odometry_lost"] == 1
            assert r.link.counters()["odometry_rebaselines"] == 0
            left_pos_rad = r.link.axis("left").wheel_pos_rad
            assert left_pos_rad is not None and abs(left_pos_rad) < 0.1  # the count restarted at 0
            frozen = r.odometry.latest()
            await r.wheels.disarm()
            stamp = r.link.counters()["encoder_estimates"]
            await wait_until(lambda: r.link.counters()["encoder_estimates"] >= stamp + 4, "fresh estimates")
            # Lost stays lost: the pose neither jumps by the new count nor moves on from it.
            assert r.odometry.latest() == frozen
            assert r.odometry.fault() is not None

    run(scenario())


def test_each_new_pose_is_announced_once_to_the_control_loop() -> None:
    async def scenario() -> None:
        async with rig() as r:
            announced: list[object] = []
            r.odometry.on_new_sample(lambda: announced.append(r.odometry.latest()))
            await wait_until(lambda: len(announced) >= 5, "five poses announced")
            # Announced after the sample changed, once per sample: each is a new one, the last the newest.
            assert all(sample is not None for sample in announced)
            assert len({id(sample) for sample in announced}) == len(announced)
            assert announced[-1] is r.odometry.latest()

    asyncio.run(scenario())


def test_an_axis_snapshot_is_made_once_per_change_and_always_shows_the_record_as_it_is() -> None:
    from drivers.odrive.link import _AxisRecord

    record = _AxisRecord("left", AxisConfig(3, 1))
    first = record.snapshot()
    assert record.snapshot() is first  # asked again without a change: the same snapshot
    record.axis_error = 0x40
    record.wheel_vel_radps = 2.5
    changed = record.snapshot()
    assert changed is not first and (changed.axis_error, changed.wheel_vel_radps, changed.node_id) == (0x40, 2.5, 3)
    assert (first.axis_error, first.wheel_vel_radps) == (0, None)  # a snapshot taken before stays as it was
    record.heartbeat_count += 1
    assert record.snapshot().heartbeat_count == 1
