"""The struct-compiled DBC layouts give exactly cantools' values, and refuse what cantools refuses."""

from __future__ import annotations

import math
import struct
from pathlib import Path
from typing import Any

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.odrive.codec import CanSimpleCodec, FrameError, compile_layout

DBC_PATH = Path(__file__).resolve().parent.parent / "config" / "odrive_cansimple.dbc"
SHIPPED = cantools.database.load_file(str(DBC_PATH), database_format="dbc", strict=True)
CODEC = CanSimpleCodec(SHIPPED, source=str(DBC_PATH))

# A user's DBC with what the shipped one lacks: scales and offsets (integer and fractional), signed
# integers of every width, a double, gaps between signals, signals out of start order, a value table,
# and messages the layouts must leave to cantools (big-endian, a signal not on a byte boundary).
USER_DBC = """VERSION ""
NS_ :
BS_:
BU_: Host Axis
BO_ 100 Scaled: 8 Axis
 SG_ Current : 32|16@1- (0.01,-5) [-400|400] "A" Host
 SG_ Temperature : 0|8@1+ (1,-40) [-40|215] "degC" Host
 SG_ Counter : 16|8@1- (2,0) [-256|254] "" Host
 SG_ Voltage : 48|16@1+ (0.5,0) [0|32767.5] "V" Host
BO_ 101 Wide: 8 Axis
 SG_ Distance : 0|64@1- (1,0) [-1E+300|1E+300] "m" Host
BO_ 102 Gaps: 8 Axis
 SG_ First : 8|16@1+ (1,0) [0|65535] "" Host
 SG_ Last : 56|8@1- (1,0) [-128|127] "" Host
BO_ 103 BigEndian: 8 Axis
 SG_ Speed : 7|16@0- (0.1,0) [-3276.8|3276.7] "" Host
BO_ 104 Unaligned: 8 Axis
 SG_ Flags : 3|12@1+ (1,0) [0|4095] "" Host
BO_ 105 FloatScaled: 8 Axis
 SG_ Gain : 0|32@1- (2.5,1) [-1E+38|1E+38] "" Host
 SG_ Mode : 32|32@1+ (1,0) [0|4294967295] "" Host
SIG_VALTYPE_ 101 Distance : 2;
SIG_VALTYPE_ 105 Gain : 1;
VAL_ 105 Mode 0 "OFF" 1 "ON" ;
"""


def user_db(tmp_path_factory: pytest.TempPathFactory) -> Any:
    path = tmp_path_factory.mktemp("dbc") / "user.dbc"
    path.write_text(USER_DBC)
    return cantools.database.load_file(str(path), database_format="dbc", strict=True)


@pytest.fixture(scope="module")
def user(tmp_path_factory: pytest.TempPathFactory) -> Any:
    return user_db(tmp_path_factory)


def same(a: Any, b: Any) -> bool:
    """Exactly the same number: type, value, the sign of a zero; NaN equals NaN."""
    if type(a) is not type(b):
        return False
    if isinstance(a, float) and math.isnan(a):
        return math.isnan(b)
    return bool(a == b) and (not isinstance(a, float) or math.copysign(1.0, a) == math.copysign(1.0, b))


def cantools_values(message: Any, data: bytes) -> dict[str, float]:
    """What the codec made of cantools' decode before the layouts: each value as a float."""
    return {str(k): float(v) for k, v in message.decode(data, decode_choices=False, scaling=True).items()}


def assert_decodes_as_cantools(message: Any, data: bytes) -> None:
    layout = compile_layout(message)
    assert layout is not None
    fast = layout.decode(data)
    slow = cantools_values(message, data)
    assert list(fast) == list(slow), "the DBC's signal order"
    for name in slow:
        assert same(fast[name], slow[name]), f"{message.name}.{name}: {fast[name]!r} != {slow[name]!r} ({data.hex()})"


def test_the_shipped_dbc_compiles_where_its_layout_allows() -> None:
    compiled = {message.name for message in SHIPPED.messages if compile_layout(message) is not None}
    # The heartbeat's 1-bit Trajectory_Done_Flag is not byte-aligned: cantools decodes that one.
    assert compiled == {message.name for message in SHIPPED.messages} - {"Heartbeat"}
    assert CODEC.layout(0x09) is not None and CODEC.layout(0x0D) is not None
    assert CODEC.layout(0x01) is None


@settings(max_examples=400, deadline=None)
@given(index=st.integers(0, len(SHIPPED.messages) - 1), seed=st.binary(min_size=8, max_size=8))
def test_every_message_of_the_shipped_dbc_decodes_exactly_as_cantools(index: int, seed: bytes) -> None:
    message = SHIPPED.messages[index]
    data = seed[:message.length]
    fast = CODEC.decode(message.frame_id, data)
    slow = cantools_values(message, data)
    assert list(fast) == list(slow)
    assert all(same(fast[name], slow[name]) for name in slow), (message.name, data.hex(), fast, slow)
    assert CODEC.decode(message.frame_id, bytearray(data)) == fast or any(math.isnan(v) for v in fast.values())


@settings(max_examples=300, deadline=None)
@given(pos=st.floats(width=32), vel=st.floats(width=32))
def test_encoder_estimates_of_any_float_decode_exactly_as_cantools(pos: float, vel: float) -> None:
    data = struct.pack("<ff", pos, vel)
    assert_decodes_as_cantools(SHIPPED.get_message_by_name("Get_Encoder_Estimates"), data)


@settings(max_examples=400, deadline=None)
@given(name=st.sampled_from(["Scaled", "Wide", "Gaps", "FloatScaled"]), data=st.binary(min_size=8, max_size=8))
def test_a_users_scaled_signed_and_gapped_layouts_decode_exactly_as_cantools(user: Any, name: str,
                                                                            data: bytes) -> None:
    assert_decodes_as_cantools(user.get_message_by_name(name), data)


def test_layouts_the_struct_path_cannot_express_are_left_to_cantools(user: Any) -> None:
    assert compile_layout(user.get_message_by_name("BigEndian")) is None
    assert compile_layout(user.get_message_by_name("Unaligned")) is None
    # Written out of start order in the DBC: the decoded dict keeps cantools' order of the signals.
    scaled = user.get_message_by_name("Scaled")
    layout = compile_layout(scaled)
    assert layout is not None
    assert list(layout.decode(bytes(8))) == list(cantools_values(scaled, bytes(8)))


@pytest.mark.parametrize("message", SHIPPED.messages, ids=[m.name for m in SHIPPED.messages])
@pytest.mark.parametrize("length", [0, 1, 4, 7, 9, 12, 64])
def test_a_short_or_long_frame_is_refused_as_before(message: Any, length: int) -> None:
    if length == message.length:
        return
    data = bytes(range(length))
    with pytest.raises(FrameError) as fast:
        CODEC.decode(message.frame_id, data)
    with pytest.raises(FrameError) as slow:
        CODEC.decode_with_cantools(message.frame_id, data)
    assert str(fast.value) == str(slow.value) == f"{message.name}: {length} data bytes, the DBC says {message.length}"


def encode_outcome(message: Any, signals: dict[str, Any], fast: bool) -> bytes | str:
    """The payload, or the error's type name."""
    try:
        if fast:
            return bytes(CODEC.encode(5, message.frame_id, signals).data)
        return bytes(message.encode(dict(signals), scaling=True, strict=True))
    except Exception as exc:
        return type(exc).__name__


ANY_NUMBER = st.one_of(st.floats(), st.floats(width=32), st.integers(-(2**40), 2**40),
                       st.sampled_from([3.4028234664e38, -3.4028234664e38, 3.5e38, 0.0, -0.0, True]))


@settings(max_examples=500, deadline=None)
@given(vel=ANY_NUMBER, torque=ANY_NUMBER, extra=st.sampled_from([None, "Input_Vel", "Typo"]))
def test_set_input_vel_encodes_and_refuses_exactly_as_cantools(vel: Any, torque: Any, extra: str | None) -> None:
    message = SHIPPED.get_message_by_name("Set_Input_Vel")
    signals: dict[str, Any] = {"Input_Vel": vel, "Input_Torque_FF": torque}
    if extra == "Typo":
        signals["Input_Vel_"] = 1.0
    elif extra is not None:
        del signals[extra]
    assert encode_outcome(message, signals, fast=True) == encode_outcome(message, signals, fast=False)


def test_the_encoded_frame_goes_to_the_node() -> None:
    msg = CODEC.encode(5, 0x0D, {"Input_Vel": -1.25, "Input_Torque_FF": 0.5})
    assert msg.arbitration_id == 5 << 5 | 0x0D and not msg.is_extended_id
    assert struct.unpack("<ff", msg.data) == (-1.25, 0.5)


@pytest.mark.parametrize("remote", [False, True])
def test_a_frame_copies_itself_as_a_plain_message_with_its_own_payload(remote: bool) -> None:
    import copy

    import can

    frame = CODEC.remote_request(3, 0x09) if remote else CODEC.encode(3, 0x0D, {"Input_Vel": 2.0,
                                                                                "Input_Torque_FF": -1.0})
    frame.channel = "vcan0"
    frame.timestamp = 12.5
    ours = copy.deepcopy(frame)
    stock = can.Message.__deepcopy__(frame, {})
    assert type(ours) is can.Message
    assert all(getattr(ours, name) == getattr(stock, name) for name in can.Message.__slots__ if name != "__weakref__")
    assert ours.equals(stock, timestamp_delta=None) and ours.timestamp == stock.timestamp
    assert ours.data is not frame.data
    if not remote:
        frame.data[0] ^= 0xFF  # the copy keeps its own payload
        assert ours.data == stock.data != frame.data


def test_frames_cross_the_virtual_bus_unchanged() -> None:
    import can

    with can.Bus(interface="virtual", channel="layouts-copy", preserve_timestamps=True) as sender, \
            can.Bus(interface="virtual", channel="layouts-copy") as receiver:
        frame = CODEC.encode(7, 0x0D, {"Input_Vel": 0.75, "Input_Torque_FF": 0.0})
        sender.send(frame)
        got = receiver.recv(1.0)
        assert got is not None and type(got) is can.Message
        assert (got.arbitration_id, bytes(got.data), got.is_extended_id) == (7 << 5 | 0x0D, bytes(frame.data), False)
