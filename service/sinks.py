"""Where the control loop's records go: the MCAP recorder, a live view, a test's observer, or nowhere."""

from __future__ import annotations

from typing import Any, Protocol

from service.tracking.telemetry import TrackerStep


class Telemetry(Protocol):
    """What the loop records to. Writes never block the loop (a sink queues and works elsewhere)."""

    def write(self, topic: str, message: dict[str, Any], log_time_ns: int | None = None) -> None: ...

    def write_step(self, step: TrackerStep) -> None: ...

    @property
    def failed(self) -> object | None:
        """Why recording stopped (printable), or None while it works."""
        ...


class NoTelemetry:
    def write(self, topic: str, message: dict[str, Any], log_time_ns: int | None = None) -> None:
        pass

    def write_step(self, step: TrackerStep) -> None:
        pass

    @property
    def failed(self) -> object | None:
        return None


class TeeTelemetry:
    """Sends every record to several sinks (the recorder, and a test's observer). A sink that
    raises does not keep the record from the others; the first exception is raised after."""

    def __init__(self, *sinks: Telemetry) -> None:
        self.sinks = sinks

    def write(self, topic: str, message: dict[str, Any], log_time_ns: int | None = None) -> None:
        error: Exception | None = None
        for sink in self.sinks:
            try:
                sink.write(topic, message, log_time_ns)
            except Exception as exc:
                error = error or exc
        if error is not None:
            raise error

    def write_step(self, step: TrackerStep) -> None:
        error: Exception | None = None
        for sink in self.sinks:
            try:
                sink.write_step(step)
            except Exception as exc:
                error = error or exc
        if error is not None:
            raise error

    @property
    def failed(self) -> object | None:
        return next((sink.failed for sink in self.sinks if sink.failed is not None), None)
