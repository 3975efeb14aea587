"""MAVLink on asyncio transports, split by role.

- :mod:`drivers.mavlink.endpoints`: endpoint strings (``udpin``, ``udpout``, ``tcp``,
  ``tcpin``, serial) parsed once, for the daemon's link and the simulated vehicle alike;
- :mod:`drivers.mavlink.framing`: frames found in bytes, decoded with pymavlink;
- :mod:`drivers.mavlink.packing`: frames of the messages sent every cycle packed from their values,
  the bytes pymavlink makes;
- :mod:`drivers.mavlink.transports`: UDP, reconnecting TCP client, raw serial;
- :mod:`drivers.mavlink.link`: :class:`MavlinkLink`, our heartbeat, ``command_long``
  with retries, routing to subscribers;
- :mod:`drivers.mavlink.names`: the message type, topics, enum names.
"""

from drivers.mavlink.endpoints import Endpoint, parse_endpoint, parse_vehicle_endpoint
from drivers.mavlink.framing import MavlinkFramer
from drivers.mavlink.link import MavlinkLink, MessageQueue
from drivers.mavlink.names import TOPIC_RX, TOPIC_TX, MavMessage, MessageCallback, command_name, result_name

__all__ = [
    "TOPIC_RX",
    "TOPIC_TX",
    "Endpoint",
    "MavMessage",
    "MavlinkFramer",
    "MavlinkLink",
    "MessageCallback",
    "MessageQueue",
    "command_name",
    "parse_endpoint",
    "parse_vehicle_endpoint",
    "result_name",
]
