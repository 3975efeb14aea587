"""The live view: the run's channels streamed over the Foxglove WebSocket protocol while it happens.

A telemetry sink beside the recorder: the same topics, schemas and messages as
the MCAP log (:mod:`service.recording.channels`), so the shipped Foxglove
layout (``config/foxglove_layout.json``) works unchanged live and on a
recording. The server is the Foxglove SDK's (``foxglove-sdk``: a Rust server
with its own threads, speaking the Foxglove WebSocket protocol to the
Foxglove app, Lichtblick or any client of that protocol).

Off the control loop, like the recorder: ``write*`` only append records to a
bounded queue (never block, never raise; a full queue drops and counts), and
never wake the publisher thread: it looks every ``LIVE_INTERVAL_S`` and takes
what came. It encodes records and hands them to the server only for the
channels some client subscribed to (a step's messages are not even built
otherwise), so with no client connected the cost is an append; it gives the
GIL up after every message, so the event loop never waits the interpreter's
5 ms switch interval for it. The server keeps at
most ``client_backlog_messages`` per client and drops a slow client's oldest
messages: a slow or stuck laptop never holds the rover up. The fixed
``map -> local_ned`` transform and the planned path are sent again every
second, so a client that connects late still has them.

The server binds to ``127.0.0.1`` unless configured otherwise; it has no
authentication, so an address other than loopback shows the run to anyone on
that network.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Final

from service.recording import channels
from service.tracking.telemetry import TrackerStep

logger = logging.getLogger(__name__)

#: How often the latched messages (the map transform, the planned path) are sent again.
LATCH_INTERVAL_S: Final = 1.0
#: How often the publisher thread looks at its queue: a viewer sees records at most this much later.
LIVE_INTERVAL_S: Final = 0.02

_Item = tuple[str, Any, int]  # topic ("" for a step), message or step, log time ns
_STOP: Final[_Item] = ("<stop>", None, 0)
_STEP: Final = ""
#: The channels a step is published on (``channels.step_messages``).
_STEP_TOPICS: Final = (channels.TOPIC_STEP, channels.TOPIC_POSE, channels.TOPIC_DESIRED_POSE, channels.TOPIC_TF)


class LiveViewError(Exception):
    """The live view cannot start: the address cannot be bound (in use, not an address of this host)."""


@dataclass(frozen=True, slots=True)
class LiveStats:
    messages_sent: int
    messages_dropped: int
    queue_depth: int


class LiveView:
    """A Foxglove WebSocket server on ``host:port`` (``port`` 0: any free port, see :attr:`port`)
    streaming the log's channels. A :class:`service.runtime.Telemetry` sink."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, *, queue_max_messages: int = 8192,
                 client_backlog_messages: int = 1024, name: str = "neurotrack") -> None:
        self.host = host
        self.requested_port = port
        self.name = name
        self.client_backlog_messages = client_backlog_messages
        # deque.append and popleft are atomic: the callers' side takes no lock.
        self._queue: deque[_Item] = deque()
        self._queue_max = queue_max_messages
        self._stop_event = threading.Event()
        self._accepting = False
        self._thread: threading.Thread | None = None
        self._server: Any = None
        self._context: Any = None
        self._channels: dict[str, Any] = {}
        self._latched: dict[str, tuple[bytes, int]] = {}
        self.sent = 0
        self.dropped = 0
        self._drop_lock = threading.Lock()

    # --- lifecycle --------------------------------------------------------------------------------

    def open(self) -> None:
        """Bind and start serving; raises :class:`LiveViewError` naming the address."""
        import foxglove  # the Rust extension loads only when a live view is asked for

        # The context must outlive open(): a collected context takes its channels with it.
        self._context = context = foxglove.Context()
        try:
            self._server = foxglove.start_server(name=self.name, host=self.host, port=self.requested_port,
                                                 context=context,
                                                 message_backlog_size=self.client_backlog_messages)
        except RuntimeError as exc:
            raise LiveViewError(f"live view: cannot serve on {self.host}:{self.requested_port}: {exc}") from exc
        for topic, spec in channels.CHANNELS.items():
            schema = foxglove.Schema(name=spec.schema_name, encoding=channels.SCHEMA_ENCODING,
                                     data=spec.schema_bytes())
            self._channels[topic] = foxglove.Channel(topic, schema=schema, message_encoding=channels.MESSAGE_ENCODING,
                                                     context=context)
        self._accepting = True
        self._thread = threading.Thread(target=self._main, name="live-view", daemon=True)
        self._thread.start()
        logger.info("live view: Foxglove WebSocket on ws://%s:%d (open it in Foxglove: Open connection, "
                    "Foxglove WebSocket)", self.host, self.port)

    def close(self) -> None:
        """Stop the publisher thread and the server. Safe to call twice."""
        if not self._accepting and self._thread is None:
            return
        self._accepting = False
        self._queue.append(_STOP)
        self._stop_event.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        for channel in self._channels.values():
            channel.close()
        if self._server is not None:
            self._server.stop()
            self._server = None

    async def __aenter__(self) -> LiveView:
        self.open()
        return self

    async def __aexit__(self, *exc: object) -> None:
        import asyncio

        await asyncio.to_thread(self.close)

    @property
    def port(self) -> int:
        """The port served (the one chosen when asked for 0)."""
        return int(self._server.port) if self._server is not None else self.requested_port

    def stats(self) -> LiveStats:
        return LiveStats(self.sent, self.dropped, len(self._queue))

    # --- the Telemetry face ------------------------------------------------------------------------

    @property
    def failed(self) -> object | None:
        """Never: a live view that cannot keep up drops, and that does not stop the rover."""
        return None

    def write(self, topic: str, message: dict[str, Any], log_time_ns: int | None = None) -> None:
        self._put((topic, message, time.time_ns() if log_time_ns is None else log_time_ns))

    def tap(self, topic: str, message: dict[str, Any]) -> None:
        self._put((topic, message, time.time_ns()))

    def write_step(self, step: TrackerStep, log_time_ns: int | None = None) -> None:
        self._put((_STEP, step, time.time_ns() if log_time_ns is None else log_time_ns))

    def _put(self, item: _Item) -> None:
        if not self._accepting:
            return
        if len(self._queue) < self._queue_max:
            self._queue.append(item)
            return
        with self._drop_lock:
            self.dropped += 1

    # --- the publisher thread ----------------------------------------------------------------------

    def _main(self) -> None:
        next_latch = 0.0
        items = self._queue
        while True:
            now = time.monotonic()
            if now >= next_latch:
                self._send_latched()
                next_latch = now + LATCH_INTERVAL_S
            if not items:
                self._stop_event.wait(max(0.0, min(LIVE_INTERVAL_S, next_latch - time.monotonic())))
            while items:
                item = items.popleft()
                if item is _STOP:
                    return
                try:
                    self._publish(item)
                except Exception:  # a bad record must not end the live view
                    logger.exception("live view: cannot publish a record on %s", item[0] or channels.TOPIC_STEP)

    def _publish(self, item: _Item) -> None:
        topic, payload, log_time_ns = item
        if topic == _STEP:
            if not any(self._channels[name].has_sinks() for name in _STEP_TOPICS):
                return  # nobody subscribed: not even built
            messages = channels.step_messages(payload, log_time_ns)
        elif topic in channels.RAW_TOPICS:
            messages = [(topic, channels.raw_batch_message([payload]))]  # the log's layout, a batch of one
        elif topic in self._channels:
            messages = [(topic, payload)]
        else:
            return
        for name, message in messages:
            channel = self._channels[name]
            latch = name == channels.TOPIC_PLANNED_PATH
            if not (latch or channel.has_sinks()):
                continue  # nobody subscribed: skip the encoding
            data = channels.encode(message)
            if latch:
                self._latched[name] = (data, log_time_ns)
            channel.log(data, log_time=log_time_ns)
            self.sent += 1
            # Hand the GIL over after each message: the event loop waking for its next cycle gets it
            # now rather than after the interpreter's switch interval (5 ms).
            time.sleep(0)

    def _send_latched(self) -> None:
        now_ns = time.time_ns()
        tf = self._channels[channels.TOPIC_TF]
        if tf.has_sinks():
            tf.log(channels.encode(channels.map_transform_message(now_ns)), log_time=now_ns)
        for name, (data, _) in self._latched.items():
            channel = self._channels[name]
            if channel.has_sinks():
                channel.log(data, log_time=now_ns)
