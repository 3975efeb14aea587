"""The project's DBC made node-aware: CANSimple frames in and out through cantools."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import can
import cantools

from drivers.interfaces import DriverInitError
from drivers.odrive.protocol import REQUIRED_MESSAGES, arbitration_id


class FrameError(ValueError):
    """A frame whose id is one of ours but whose payload is not what the DBC says."""


class CanSimpleCodec:
    """The project's DBC, made node-aware: CANSimple frames in and out through cantools."""

    def __init__(self, db: Any, source: str = "<dbc>") -> None:
        self._source = source
        self._by_cmd: dict[int, Any] = {}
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

    def encode(self, node_id: int, cmd_id: int, signals: Mapping[str, float]) -> can.Message:
        message = self._by_cmd[cmd_id]
        data = message.encode(dict(signals), scaling=True, strict=True)
        return can.Message(
            arbitration_id=arbitration_id(node_id, cmd_id),
            data=data,
            is_extended_id=False,
        )

    def remote_request(self, node_id: int, cmd_id: int) -> can.Message:
        """An RTR frame asking the axis for a ``Get_*`` message."""
        message = self._by_cmd[cmd_id]
        return can.Message(
            arbitration_id=arbitration_id(node_id, cmd_id),
            is_extended_id=False,
            is_remote_frame=True,
            dlc=message.length,
        )

    def decode(self, cmd_id: int, data: bytes) -> dict[str, float]:
        """Decode a payload of ``cmd_id``; raise :class:`FrameError` for a wrong length."""
        message = self._by_cmd[cmd_id]
        if len(data) != message.length:
            raise FrameError(f"{message.name}: {len(data)} data bytes, the DBC says {message.length}")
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


