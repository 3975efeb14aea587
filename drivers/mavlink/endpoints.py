"""MAVLink endpoint strings, written as pymavlink writes them.

- ``udpin:HOST:PORT``: listen on a UDP port;
- ``udpout:HOST:PORT``: send there, and hear replies on the same socket;
- ``tcp:HOST:PORT``: a TCP client;
- ``tcpin:HOST:PORT``: a TCP server (the simulated vehicle's side; the daemon's link refuses it);
- ``DEVICE:BAUD``: a serial port (``/dev/ttyACM0:115200``).
"""

from __future__ import annotations

import re
import termios
from dataclasses import dataclass
from typing import Literal

BAUD_RATES: dict[int, int] = {
    int(name[1:]): getattr(termios, name)
    for name in dir(termios)
    if re.fullmatch(r"B\d+", name) and int(name[1:]) > 0
}


@dataclass(frozen=True, slots=True)
class Endpoint:
    """A parsed endpoint string; ``host``/``port`` for sockets, ``device``/``baud`` for serial."""

    kind: Literal["udpin", "udpout", "tcp", "tcpin", "serial"]
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"{self.device}:{self.baud}"
        return f"{self.kind}:{self.host}:{self.port}"


_HOST_PORT = re.compile(r"^(?P<host>[^:\s]+):(?P<port>\d{1,5})$")
_FORMS = "udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT or DEVICE:BAUD"


def _parse_socket(text: str, kind: str) -> Endpoint | None:
    prefix = kind + ":"
    if not text.startswith(prefix):
        return None
    match = _HOST_PORT.match(text[len(prefix):])
    if match is None:
        raise ValueError(f"MAVLink endpoint {text!r}: expected {kind}:HOST:PORT")
    port = int(match["port"])
    lowest = 0 if kind in ("udpin", "tcpin") else 1
    if not lowest <= port <= 65535:
        raise ValueError(f"MAVLink endpoint {text!r}: port {port} outside {lowest}..65535")
    return Endpoint(kind=kind, host=match["host"], port=port)  # type: ignore[arg-type]


def parse_endpoint(text: str) -> Endpoint:
    """Parse a client's endpoint string (the daemon's link); raise ``ValueError`` naming what is
    wrong with it."""
    for kind in ("udpin", "udpout", "tcp"):
        endpoint = _parse_socket(text, kind)
        if endpoint is not None:
            return endpoint
    if text.split(":", 1)[0] in ("udp", "tcpin", "udpbcast", "serial"):
        raise ValueError(f"MAVLink endpoint {text!r}: not supported here; use one of {_FORMS}")
    device, sep, baud_text = text.rpartition(":")
    if not sep or not device or not baud_text.isdigit():
        raise ValueError(f"MAVLink endpoint {text!r}: expected one of {_FORMS}")
    baud = int(baud_text)
    if baud not in BAUD_RATES:
        raise ValueError(
            f"MAVLink endpoint {text!r}: baud rate {baud} not supported by termios "
            f"(e.g. 57600, 115200, 921600)")
    return Endpoint(kind="serial", device=device, baud=baud)


_SERVER_FORMS = "udpin:HOST:PORT, udpout:HOST:PORT or tcpin:HOST:PORT"


def parse_vehicle_endpoint(text: str) -> Endpoint:
    """Parse a vehicle's endpoint string (the simulated vehicle's side): ``udpin``, ``udpout``
    or ``tcpin`` (``tcp:`` means ``tcpin`` there, as SITL's ``--serialN tcp:N`` listens)."""
    if text.startswith("tcp:"):
        text = "tcpin:" + text[len("tcp:"):]
    for kind in ("udpin", "udpout", "tcpin"):
        try:
            endpoint = _parse_socket(text, kind)
        except ValueError:
            break
        if endpoint is not None:
            return endpoint
    raise ValueError(f"simulated vehicle endpoint {text!r}: expected {_SERVER_FORMS}")
