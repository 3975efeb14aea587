"""The project's DBC made node-aware: CANSimple frames in and out, as the DBC says.

The DBC is the truth (a user may give their own). At load, each message whose signals are all
byte-aligned little-endian integers or floats (no multiplexing) gets a :class:`StructLayout`: one
``struct`` format for the whole payload, compiled from the DBC's own signal definitions, that decodes
a frame in one ``unpack`` with each signal's scale and offset applied as cantools applies them
(``raw * scale + offset``, the raw value itself for an identity conversion). It gives exactly
cantools' values (``tests/test_dbc.py`` checks every message of the shipped DBC over random
payloads) at a fraction of the cost: cantools decodes through bitstruct both byte orders and builds
its result signal by signal, some 5 us a frame. Any other message is decoded by cantools. Encoding
takes the same path for messages of identity-scaled floats whose given values cantools would accept
as they are (the exact signal names, numbers within the DBC's range); anything else goes to
cantools, so that a refusal is cantools' own.
"""

from __future__ import annotations

import copy
import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import cantools
from cantools.database.conversion import IdentityConversion

from drivers.interfaces import DriverInitError
from drivers.odrive.protocol import REQUIRED_MESSAGES, arbitration_id


class CanFrame(can.Message):
    """A ``can.Message`` that copies itself cheaply. python-can's ``virtual`` bus (the embedded
    demo's, the tests') deep-copies every frame it sends, once per receiver, and ``Message``'s own
    ``__deepcopy__`` copies the payload through ``copy``'s generic path (``__reduce_ex__``), some ten
    microseconds a frame. The copy made here is the same plain ``can.Message``, with its own copy of
    the payload. On SocketCAN a send is a socket write and no copy is made."""

    __slots__ = ()

    def __deepcopy__(self, memo: dict[int, Any] | None) -> can.Message:
        channel = self.channel
        return can.Message(
            timestamp=self.timestamp,
            arbitration_id=self.arbitration_id,
            is_extended_id=self.is_extended_id,
            is_remote_frame=self.is_remote_frame,
            is_error_frame=self.is_error_frame,
            channel=channel if channel is None or type(channel) in (str, int) else copy.deepcopy(channel, memo),
            dlc=self.dlc,
            data=bytearray(self.data),
            is_fd=self.is_fd,
            is_rx=self.is_rx,
            bitrate_switch=self.bitrate_switch,
            error_state_indicator=self.error_state_indicator,
        )


class FrameError(ValueError):
    """A frame whose id is one of ours but whose payload is not what the DBC says."""


#: struct codes of a byte-aligned little-endian signal by (is_float, is_signed, length in bits).
_STRUCT_CODES: Mapping[tuple[bool, bool, int], str] = {
    (True, True, 32): "f", (True, False, 32): "f", (True, True, 64): "d", (True, False, 64): "d",
    (False, True, 8): "b", (False, False, 8): "B", (False, True, 16): "h", (False, False, 16): "H",
    (False, True, 32): "i", (False, False, 32): "I", (False, True, 64): "q", (False, False, 64): "Q",
}


@dataclass(frozen=True, slots=True)
class StructLayout:
    """One DBC message as a single ``struct`` format (see the module's docstring)."""

    names: tuple[str, ...]
    #: Per signal (in ``names`` order): None for an identity conversion, else its (scale, offset).
    scalings: tuple[tuple[Any, Any] | None, ...]
    unpack: Callable[[Any], tuple[Any, ...]]
    pack: Callable[..., bytes]
    #: The encode fast path applies: every signal an identity-scaled float with a range.
    encodable: bool
    #: Per signal: the lowest and highest value cantools' strict encode accepts as they are.
    ranges: tuple[tuple[float, float], ...]
    #: Some signal is a float (only then can a decoded value be non-finite).
    has_float: bool
    #: Every signal has an identity conversion (its value is the raw number).
    identity: bool

    #: The DBC's order of the signals where it is not ``names``' (the decoded dict keeps the DBC's order).
    dbc_order: tuple[str, ...] | None

    def decode(self, data: Any) -> dict[str, float]:
        raws = self.unpack(data)
        if self.identity:
            decoded = dict(zip(self.names, map(float, raws), strict=True))
        else:
            decoded = {name: float(raw if scaling is None else raw * scaling[0] + scaling[1])
                       for name, raw, scaling in zip(self.names, raws, self.scalings, strict=True)}
        if self.dbc_order is not None:
            return {name: decoded[name] for name in self.dbc_order}
        return decoded

    def encode(self, signals: Mapping[str, float]) -> bytes | None:
        """The payload, or None where cantools must judge (other names, a value out of range, not a number)."""
        if not self.encodable or len(signals) != len(self.names):
            return None
        values = []
        for name, (low, high) in zip(self.names, self.ranges, strict=True):
            value = signals.get(name)
            if type(value) is not float and type(value) is not int:
                return None
            if not low <= value <= high:  # NaN too: cantools' own rules decide
                return None
            values.append(value)
        return self.pack(*values)


def compile_layout(message: Any) -> StructLayout | None:
    """The :class:`StructLayout` of a cantools message, or None where cantools must decode it."""
    if message.is_container or message.is_multiplexed() or not message.signals:
        return None
    signals = sorted(message.signals, key=lambda signal: signal.start)
    fmt = "<"
    position_bits = 0
    for signal in signals:
        code = _STRUCT_CODES.get((bool(signal.is_float), bool(signal.is_signed), signal.length))
        if (code is None or signal.byte_order != "little_endian" or signal.start % 8 != 0
                or signal.start < position_bits or signal.multiplexer_ids):
            return None
        fmt += "x" * ((signal.start - position_bits) // 8) + code
        position_bits = signal.start + signal.length
    if position_bits > 8 * message.length:
        return None
    fmt += "x" * (message.length - position_bits // 8)
    layout = struct.Struct(fmt)
    if layout.size != message.length:
        return None
    scalings: list[tuple[Any, Any] | None] = []
    ranges: list[tuple[float, float]] = []
    encodable = True
    for signal in signals:
        conversion = signal.conversion
        identity = isinstance(conversion, IdentityConversion)
        scalings.append(None if identity else (conversion.scale, conversion.offset))
        if not (identity and signal.is_float and signal.minimum is not None and signal.maximum is not None):
            encodable = False
            ranges.append((0.0, -1.0))
            continue
        # cantools' strict check: minimum - |scale|*1e-6 <= value <= maximum + |scale|*1e-6.
        tolerance = abs(conversion.scale) * 1e-6
        ranges.append((signal.minimum - tolerance, signal.maximum + tolerance))
    return StructLayout(names=tuple(str(signal.name) for signal in signals), scalings=tuple(scalings),
                        unpack=layout.unpack, pack=layout.pack, encodable=encodable, ranges=tuple(ranges),
                        has_float=any(signal.is_float for signal in signals),
                        identity=not any(scalings),
                        dbc_order=None if signals == list(message.signals) else
                        tuple(str(signal.name) for signal in message.signals))


class CanSimpleCodec:
    """The project's DBC, made node-aware: CANSimple frames in and out (struct-compiled where the DBC's
    layout allows, through cantools otherwise)."""

    def __init__(self, db: Any, source: str = "<dbc>") -> None:
        self._source = source
        self._by_cmd: dict[int, Any] = {}
        self._layouts: dict[int, StructLayout] = {}
        for cmd_id, (name, signal_names) in REQUIRED_MESSAGES.items():
            try:
                message = db.get_message_by_name(name)
            except KeyError:
                raise DriverInitError(f"{source}: DBC has no message {name!r} (CANSimple 0x{cmd_id:02X})") from None
            if message.frame_id != cmd_id:
                raise DriverInitError(
                    f"{source}: DBC message {name!r} has frame id 0x{message.frame_id:X}, "
                    f"expected 0x{cmd_id:02X} (the id of node 0)"
                )
            present = {signal.name for signal in message.signals}
            missing = [s for s in signal_names if s not in present]
            if missing:
                raise DriverInitError(f"{source}: DBC message {name!r} lacks signals {missing}")
            self._by_cmd[cmd_id] = message
            layout = compile_layout(message)
            if layout is not None:
                self._layouts[cmd_id] = layout

    @classmethod
    def load(cls, path: Path) -> CanSimpleCodec:
        """Load and check the DBC; raise :class:`DriverInitError` naming the file."""
        try:
            db = cantools.database.load_file(str(path), database_format="dbc", strict=True)
        except FileNotFoundError:
            raise DriverInitError(f"ODrive DBC file not found: {path}") from None
        except Exception as exc:  # cantools raises several parse error types
            raise DriverInitError(f"ODrive DBC file {path} cannot be parsed: {exc}") from exc
        return cls(db, source=str(path))

    def message(self, cmd_id: int) -> Any:
        return self._by_cmd[cmd_id]

    def name(self, cmd_id: int) -> str | None:
        message = self._by_cmd.get(cmd_id)
        return None if message is None else str(message.name)

    def layout(self, cmd_id: int) -> StructLayout | None:
        """The compiled layout of ``cmd_id``'s message, None where cantools decodes it."""
        return self._layouts.get(cmd_id)

    def may_be_nonfinite(self, cmd_id: int) -> bool:
        """A decoded value of ``cmd_id`` can be NaN or infinite (it has a float or a scaled signal)."""
        layout = self._layouts.get(cmd_id)
        return layout is None or layout.has_float or not layout.identity

    def encode(self, node_id: int, cmd_id: int, signals: Mapping[str, float]) -> can.Message:
        layout = self._layouts.get(cmd_id)
        data = None if layout is None else layout.encode(signals)
        if data is None:
            data = self._by_cmd[cmd_id].encode(dict(signals), scaling=True, strict=True)
        return CanFrame(
            arbitration_id=arbitration_id(node_id, cmd_id),
            data=data,
            is_extended_id=False,
        )

    def remote_request(self, node_id: int, cmd_id: int) -> can.Message:
        """An RTR frame asking the axis for a ``Get_*`` message."""
        message = self._by_cmd[cmd_id]
        return CanFrame(
            arbitration_id=arbitration_id(node_id, cmd_id),
            is_extended_id=False,
            is_remote_frame=True,
            dlc=message.length,
        )

    def decode(self, cmd_id: int, data: bytes | bytearray) -> dict[str, float]:
        """Decode a payload of ``cmd_id``; raise :class:`FrameError` for a wrong length."""
        message = self._by_cmd[cmd_id]
        if len(data) != message.length:
            raise FrameError(f"{message.name}: {len(data)} data bytes, the DBC says {message.length}")
        layout = self._layouts.get(cmd_id)
        if layout is not None:
            return layout.decode(data)
        return self.decode_with_cantools(cmd_id, data)

    def decode_with_cantools(self, cmd_id: int, data: bytes | bytearray) -> dict[str, float]:
        """:meth:`decode` through cantools alone (what the compiled layouts must equal)."""
        message = self._by_cmd[cmd_id]
        if len(data) != message.length:
            raise FrameError(f"{message.name}: {len(data)} data bytes, the DBC says {message.length}")
        data = bytes(data)
        try:
            decoded = message.decode(data, decode_choices=False, scaling=True)
        except Exception as exc:  # cantools DecodeError and struct errors
            raise FrameError(f"{message.name}: cannot decode {data.hex()}: {exc}") from exc
        return {str(k): float(v) for k, v in decoded.items()}

    def bit_names(self, cmd_id: int, signal_name: str, bits: int) -> list[str]:
        """Names (from the DBC value table) of the bits set in a bit-field signal."""
        signal = self._by_cmd[cmd_id].get_signal_by_name(signal_name)
        choices = signal.choices or {}
        names: list[str] = []
        for bit in range(32):
            if bits & (1 << bit):
                name = choices.get(1 << bit)
                names.append(str(name) if name is not None else f"bit{bit}")
        return names

    def choice_name(self, cmd_id: int, signal_name: str, value: int) -> str:
        signal = self._by_cmd[cmd_id].get_signal_by_name(signal_name)
        name = (signal.choices or {}).get(value)
        return str(name) if name is not None else str(value)


