"""The project's ODrive CANSimple DBC: layouts, value tables, round trips, and the frames the driver sends."""

from __future__ import annotations

import asyncio
import math
import uuid
from pathlib import Path
from typing import Any

import can
import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.interfaces import DriverInitError
from drivers.odrive import (
    REQUIRED_MESSAGES,
    AxisConfig,
    CanSimpleCodec,
    OdriveCanLink,
    OdriveWheels,
    arbitration_id,
    describe_error_frame,
    split_arbitration_id,
)
from service.tracking.types import DriveCommand, Twist2D, WheelSpeeds
from sim.odrive import OdriveSimOptions, SimulatedOdriveRover

DBC_PATH = Path(__file__).resolve().parent.parent / "config" / "odrive_cansimple.dbc"


@pytest.fixture(scope="module")
def db() -> Any:
    return cantools.database.load_file(str(DBC_PATH), database_format="dbc", strict=True)


# (message, frame id, length, [(signal, start bit, bits, is_float, is_signed)]) from the ODrive
# CAN protocol documentation, firmware 0.6: little-endian, floats IEEE 754 single.
DOCUMENTED_LAYOUT = [
    ("Heartbeat", 0x01, 8, [("Axis_Error", 0, 32, False, False), ("Axis_State", 32, 8, False, False),
                            ("Procedure_Result", 40, 8, False, False), ("Trajectory_Done_Flag", 48, 1, False, False)]),
    ("Get_Error", 0x03, 8, [("Active_Errors", 0, 32, False, False), ("Disarm_Reason", 32, 32, False, False)]),
    ("Set_Axis_State", 0x07, 8, [("Axis_Requested_State", 0, 32, False, False)]),
    ("Get_Encoder_Estimates", 0x09, 8, [("Pos_Estimate", 0, 32, True, True), ("Vel_Estimate", 32, 32, True, True)]),
    ("Set_Controller_Mode", 0x0B, 8, [("Control_Mode", 0, 32, False, False), ("Input_Mode", 32, 32, False, False)]),
    ("Set_Input_Vel", 0x0D, 8, [("Input_Vel", 0, 32, True, True), ("Input_Torque_FF", 32, 32, True, True)]),
    ("Clear_Errors", 0x18, 1, [("Identify", 0, 8, False, False)]),
]


@pytest.mark.parametrize(("name", "frame_id", "length", "signals"), DOCUMENTED_LAYOUT,
                         ids=[row[0] for row in DOCUMENTED_LAYOUT])
def test_layout_matches_the_protocol_documentation(
    db: Any, name: str, frame_id: int, length: int,
    signals: list[tuple[str, int, int, bool, bool]],
) -> None:
    message = db.get_message_by_name(name)
    assert message.frame_id == frame_id
    assert not message.is_extended_frame
    assert message.length == length
    got = [(s.name, s.start, s.length, s.is_float, s.is_signed) for s in message.signals]
    assert sorted(got) == sorted(signals)
    assert all(s.byte_order == "little_endian" for s in message.signals)


def test_every_required_message_is_in_the_dbc(db: Any) -> None:
    for cmd_id, (name, _signals) in REQUIRED_MESSAGES.items():
        assert db.get_message_by_frame_id(cmd_id).name == name


def test_value_tables_carry_the_odrive_enums(db: Any) -> None:
    state = db.get_message_by_name("Heartbeat").get_signal_by_name("Axis_State").choices
    assert state[1] == "IDLE" and state[8] == "CLOSED_LOOP_CONTROL"
    requested = db.get_message_by_name("Set_Axis_State").get_signal_by_name("Axis_Requested_State").choices
    assert dict(requested) == dict(state)
    modes = db.get_message_by_name("Set_Controller_Mode")
    assert modes.get_signal_by_name("Control_Mode").choices[2] == "VELOCITY_CONTROL"
    assert modes.get_signal_by_name("Input_Mode").choices[1] == "PASSTHROUGH"
    assert modes.get_signal_by_name("Input_Mode").choices[2] == "VEL_RAMP"
    errors = db.get_message_by_name("Heartbeat").get_signal_by_name("Axis_Error").choices
    assert errors[0x0100_0000] == "WATCHDOG_TIMER_EXPIRED"
    # Every named error is a single bit, so a bit field can be spelled out bit by bit.
    assert all(value == 0 or value & (value - 1) == 0 for value in errors)


uint32 = st.integers(min_value=0, max_value=2**32 - 1)
float32 = st.floats(width=32, allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None)
@given(
    axis_error=uint32, axis_state=st.integers(0, 255), procedure_result=st.integers(0, 255),
    done=st.integers(0, 1), active=uint32, reason=uint32, requested=uint32, pos=float32, vel=float32,
    control_mode=uint32, input_mode=uint32, input_vel=float32, torque=float32, identify=st.integers(0, 1),
)
def test_every_message_round_trips(
    db: Any, axis_error: int, axis_state: int, procedure_result: int, done: int,
    active: int, reason: int, requested: int, pos: float, vel: float, control_mode: int, input_mode: int,
    input_vel: float, torque: float, identify: int,
) -> None:
    values: dict[str, dict[str, float]] = {
        "Heartbeat": {"Axis_Error": axis_error, "Axis_State": axis_state, "Procedure_Result": procedure_result,
                      "Trajectory_Done_Flag": done},
        "Get_Error": {"Active_Errors": active, "Disarm_Reason": reason},
        "Set_Axis_State": {"Axis_Requested_State": requested},
        "Get_Encoder_Estimates": {"Pos_Estimate": pos, "Vel_Estimate": vel},
        "Set_Controller_Mode": {"Control_Mode": control_mode, "Input_Mode": input_mode},
        "Set_Input_Vel": {"Input_Vel": input_vel, "Input_Torque_FF": torque},
        "Clear_Errors": {"Identify": identify},
    }
    for name, signals in values.items():
        message = db.get_message_by_name(name)
        data = message.encode(signals)
        assert len(data) == message.length
        assert message.decode(data, decode_choices=False) == signals, name


def test_floats_are_little_endian_ieee754(db: Any) -> None:
    data = db.get_message_by_name("Set_Input_Vel").encode({"Input_Vel": 1.5, "Input_Torque_FF": -2.0})
    assert data.hex() == "0000c03f000000c0"


def test_codec_puts_the_node_id_in_the_arbitration_id(db: Any) -> None:
    codec = CanSimpleCodec(db)
    msg = codec.encode(3, 0x0D, {"Input_Vel": 2.0, "Input_Torque_FF": 0.0})
    assert msg.arbitration_id == 0x6D == arbitration_id(3, 0x0D)
    assert not msg.is_extended_id
    assert split_arbitration_id(msg.arbitration_id) == (3, 0x0D)
    assert codec.decode(0x0D, bytes(msg.data)) == {"Input_Vel": 2.0, "Input_Torque_FF": 0.0}
    with pytest.raises(ValueError, match="node id"):
        arbitration_id(64, 1)


def test_codec_spells_out_error_bits(db: Any) -> None:
    codec = CanSimpleCodec(db)
    assert codec.bit_names(0x01, "Axis_Error", 0x0100_0020) == ["DRV_FAULT", "WATCHDOG_TIMER_EXPIRED"]
    assert codec.bit_names(0x01, "Axis_Error", 0x80) == ["bit7"]


def test_a_dbc_without_a_needed_message_is_refused(tmp_path: Path) -> None:
    text = DBC_PATH.read_text()
    start = text.index("BO_ 13 Set_Input_Vel")
    end = text.index("BO_ 24 Clear_Errors")
    broken = text[:start] + text[end:]
    broken = "\n".join(line for line in broken.splitlines() if " 13 " not in line)
    path = tmp_path / "broken.dbc"
    path.write_text(broken)
    with pytest.raises(DriverInitError, match=r"broken\.dbc.*Set_Input_Vel"):
        CanSimpleCodec.load(path)
    with pytest.raises(DriverInitError, match="not found"):
        CanSimpleCodec.load(tmp_path / "missing.dbc")


def test_error_frames_are_decoded() -> None:
    msg = can.Message(arbitration_id=0x044, is_error_frame=True, data=bytes([0, 0x24, 0, 0, 0, 0, 130, 7]))
    classes, details = describe_error_frame(msg)
    assert classes == ["controller", "bus-off"]
    assert details["controller"] == ["rx-warning", "tx-passive"]
    assert (details["tx_error_count"], details["rx_error_count"]) == (130, 7)


def test_set_input_vel_on_the_bus_carries_turns_per_second_with_sign_and_gear(
    db: Any,
) -> None:
    """A frame OdriveWheels.send puts on the bus decodes to wheel rad/s / 2π * gear * direction."""
    gear_ratio = 3.5
    left, right = AxisConfig(node_id=5, direction=-1), AxisConfig(node_id=9, direction=1)
    channel = f"dbc-{uuid.uuid4().hex}"

    async def scenario() -> list[can.Message]:
        sim = SimulatedOdriveRover(OdriveSimOptions(
            can_channel=channel, left_node_id=5, right_node_id=9, left_direction=-1, right_direction=1,
            gear_ratio=gear_ratio))
        link = OdriveCanLink(interface="virtual", channel=channel, bitrate=None, dbc_path=DBC_PATH, left=left,
                             right=right, gear_ratio=gear_ratio, heartbeat_timeout_s=0.5)
        wheels = OdriveWheels(link, arm_timeout_s=5.0)
        async with sim, link:
            tasks = [asyncio.create_task(sim.run()), asyncio.create_task(link.run())]
            try:
                await asyncio.wait_for(wheels.wait_available(), 10.0)
                await wheels.arm()
                spy = can.Bus(interface="virtual", channel=channel)
                try:
                    wheels.send(DriveCommand(Twist2D(0.0, 0.0), WheelSpeeds(left_radps=2.0, right_radps=-3.0)))
                    frames = [await asyncio.to_thread(spy.recv, 2.0) for _ in range(2)]
                finally:
                    spy.shutdown()
                await wheels.disarm()
            finally:
                for task in tasks:
                    task.cancel()
                await asyncio.gather(*tasks, return_exceptions=True)
        return [frame for frame in frames if frame is not None]

    frames = asyncio.run(scenario())
    assert [frame.arbitration_id for frame in frames] == [5 << 5 | 0x0D, 9 << 5 | 0x0D]
    message = db.get_message_by_frame_id(0x0D)
    decoded: list[Any] = [message.decode(bytes(frame.data)) for frame in frames]
    assert decoded[0]["Input_Vel"] == pytest.approx(2.0 / (2 * math.pi) * gear_ratio * -1, rel=1e-6)
    assert decoded[1]["Input_Vel"] == pytest.approx(-3.0 / (2 * math.pi) * gear_ratio * 1, rel=1e-6)
    assert decoded[0]["Input_Torque_FF"] == 0.0
