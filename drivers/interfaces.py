"""Role interfaces that every driver implements, and the errors drivers raise.

Nothing above ``drivers/`` sees a ``can.Message`` or a MAVLink message object:
a driver turns wire messages into the value types of :mod:`service.tracking.types` at
the edge.

A driver module provides a *link* (the open bus or socket, an async context
manager with a receive task ``run()``) and one or both roles on top of it:

- a :class:`PoseSource` (wheel odometry, an autopilot's pose), and
- an :class:`Actuator` (ODrive axes, an autopilot's guided mode).

The runtime enters every link in one ``AsyncExitStack``, starts each link's
``run()`` in its one ``TaskGroup``, and only then uses the roles. All methods
are called on the event loop; the non-async ones never block.
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Self

from service.tracking.types import DriveCommand, PoseSample, WheelFeedback

#: Called by a driver for every raw frame or message it sends or receives:
#: ``tap(topic, message)`` with a JSON-serialisable dict that includes
#: ``"t_monotonic_s"``. The recorder uses it to keep raw traffic on its own
#: channels. It must not block.
RawTap = Callable[[str, dict[str, Any]], None]


class DriverError(Exception):
    """Base class of every error a driver raises."""


class DriverInitError(DriverError):
    """The link could not be opened: no such CAN interface, a serial port that
    does not exist or is busy, a UDP port already bound, a DBC file missing."""


class DriverOperationError(DriverError):
    """The link is open but an operation failed: a command refused by the
    autopilot, an axis that reports an error when asked to arm."""


class DriverTimeoutError(DriverError):
    """A device did not answer in time: no heartbeat from an axis, an arming
    request never confirmed, a mission download whose retries ran out."""


@dataclass(frozen=True, slots=True)
class Fault:
    """Why a role cannot be trusted right now.

    ``takeover`` is set when someone else has taken control (a pilot switched
    the autopilot out of GUIDED, or disarmed it): then the daemon stops
    commanding at once instead of ramping down, and says so.
    """

    cause: str
    takeover: bool = False
    #: It cannot clear by itself (a stream rate below the minimum, a changed mission after a reboot):
    #: start-up fails at once naming it, rather than waiting out its timeout.
    permanent: bool = False


class Link(abc.ABC):
    """An open connection with a receive task.

    ``async with link:`` opens it and closes it (closing twice is harmless);
    ``await link.run()`` receives until cancelled.
    """

    name: str = "link"

    async def __aenter__(self) -> Self:
        try:
            await self.open()
        except BaseException:
            await self.close()  # a half-opened link must not leak its bus or socket
            raise
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()

    @abc.abstractmethod
    async def open(self) -> None:
        """Open the bus or socket; raise :class:`DriverInitError` if it cannot."""

    @abc.abstractmethod
    async def close(self) -> None:
        """Release everything; safe to call twice and after a failed open."""

    @abc.abstractmethod
    async def run(self) -> None:
        """Receive and dispatch until cancelled. Must never raise for bad input."""

    def counters(self) -> Mapping[str, int]:
        """Monotonic counters for the log: frames received, malformed, dropped..."""
        return {}


class PoseSource(abc.ABC):
    """Gives the newest measured pose of the rover, and says when there is a new one."""

    name: str = "pose"
    _sample_listeners: tuple[Callable[[], None], ...] = ()

    @abc.abstractmethod
    def latest(self) -> PoseSample | None:
        """The newest pose, with the monotonic time it was measured; None before the first."""

    def on_new_sample(self, listener: Callable[[], None]) -> None:
        """Have ``listener()`` called, on the event loop, each time :meth:`latest` gives a new sample
        (the control loop then reacts to it rather than waiting for its next tick). It must not block."""
        self._sample_listeners = (*self._sample_listeners, listener)

    def _announce_sample(self) -> None:
        """For implementations: call right after :meth:`latest` changed."""
        for listener in self._sample_listeners:
            listener()

    def describe(self) -> str:
        """What this pose comes from (link, channel, ids), for start-up errors."""
        return self.name

    def fault(self) -> Fault | None:
        """A reason the pose cannot be trusted (beyond staleness, which the
        runtime judges from ``measured_monotonic_s``), e.g. an autopilot reboot."""
        return None


class Actuator(abc.ABC):
    """Drives the rover."""

    name: str = "actuator"

    @abc.abstractmethod
    async def wait_available(self) -> None:
        """Return once the device is present and able to be armed (axes heard,
        autopilot ready to arm). Cancelled by the caller's timeout."""

    @abc.abstractmethod
    async def arm(self) -> None:
        """Make the device obey velocity commands (closed-loop control, GUIDED
        and armed); return when the device confirms it. Raise
        :class:`DriverTimeoutError` or :class:`DriverOperationError` if not."""

    @abc.abstractmethod
    def send(self, command: DriveCommand) -> None:
        """Queue one velocity command; called once per control cycle. Never blocks;
        a full transmit buffer is counted, not raised."""

    @abc.abstractmethod
    async def disarm(self) -> None:
        """Stop obeying: zero velocity, then axes idle (or the autopilot to HOLD
        when configured). Never raises; best effort on a broken link."""

    def describe(self) -> str:
        """What this actuator drives (link, channel, ids, what was heard), for start-up errors."""
        return self.name

    def feedback(self) -> WheelFeedback | None:
        """The newest measured wheel speeds, when the device reports them."""
        return None

    def fault(self) -> Fault | None:
        """A reason the device cannot be trusted right now, or None."""
        return None
