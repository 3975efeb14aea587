"""The MAVLink raw tap's fields are exactly ``to_dict()`` made JSON-safe, for every kind of field."""

from __future__ import annotations

import math
from typing import Any

from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from drivers.mavlink.link import _json_safe, tap_fields


def reference_fields(msg: Any) -> dict[str, Any]:
    """What the tap recorded before: pymavlink's own to_dict, its type name dropped, the key hidden."""
    fields = msg.to_dict()
    fields.pop("mavpackettype", None)
    if "secret_key" in fields:
        fields["secret_key"] = "<not recorded>"
    safe: dict[str, Any] = _json_safe(fields)
    return safe


def same(a: Any, b: Any) -> bool:
    if type(a) is not type(b):
        return False
    if isinstance(a, dict):
        return list(a) == list(b) and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float):
        return a == b and math.copysign(1.0, a) == math.copysign(1.0, b)
    return bool(a == b)


def decoded(msg: Any) -> Any:
    """The message as the link sees it: packed and parsed back from the wire."""
    sender = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    parser = mavlink.MAVLink(None)
    return parser.decode(bytearray(msg.pack(sender)))


FLOATS = st.one_of(st.floats(width=32), st.sampled_from([math.nan, math.inf, -math.inf, -0.0]))


@settings(max_examples=200, deadline=None)
@given(x=FLOATS, vx=FLOATS, q=st.lists(FLOATS, min_size=4, max_size=4), text=st.text(max_size=50),
       key=st.binary(min_size=32, max_size=32), param_id=st.text(alphabet="abcdefgh_XYZ", max_size=16))
def test_tap_fields_equal_to_dict_made_json_safe(x: float, vx: float, q: list[float], text: str, key: bytes,
                                                  param_id: str) -> None:
    messages = [
        mavlink.MAVLink_local_position_ned_message(123, x, 2.0, -0.5, vx, 0.0, 0.25),
        mavlink.MAVLink_heartbeat_message(10, 3, 217, 15, 4, 3),
        mavlink.MAVLink_attitude_quaternion_message(5, q[0], q[1], q[2], q[3], 0.1, 0.2, 0.3, q),
        mavlink.MAVLink_statustext_message(6, text.encode("utf-8")[:50], 0, 0),
        mavlink.MAVLink_param_value_message(param_id.encode(), x, 9, 100, 3),
        mavlink.MAVLink_setup_signing_message(1, 1, key, 123456),
        mavlink.MAVLink_set_position_target_local_ned_message(1, 1, 1, 8, 0b0000_0101_1100_0111, 0.0, 0.0, 0.0,
                                                              vx, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, x),
    ]
    for msg in messages:
        for seen in (msg, decoded(msg)):
            ours, before = tap_fields(seen), reference_fields(seen)
            assert same(ours, before), (seen.get_type(), ours, before)


def test_the_signing_key_is_never_recorded() -> None:
    msg = decoded(mavlink.MAVLink_setup_signing_message(1, 1, bytes(range(32)), 7))
    assert tap_fields(msg)["secret_key"] == "<not recorded>"
