"""The control loop's clock: an absolute, drift-free monotonic schedule that counts what it misses.

Cycle ``k`` owns the slot ``(start + (k-1)·period, start + k·period]`` and runs once in it: at the
slot's end (its deadline) or, when the schedule is told of fresh input (:meth:`FixedRateSchedule.wake`,
a new pose), as soon as input arrives within the slot. Reacting to a fresh pose takes the wait for
the next tick out of the pose-to-wheel latency; the rate stays the fixed one, one cycle per slot, and
the controller integrates with the measured time between cycles anyway. Input that arrived before
the slot opened does not count: a cycle run at its slot's opening for a pose of the previous slot
would leave every later pose one slot late, a pattern that would hold for ever.
"""

from __future__ import annotations

import asyncio
import math
import select
import selectors
from collections.abc import Callable, Coroutine
from typing import Any, Final, TypeVar

from service.systemd import SystemdNotifier

T = TypeVar("T")

#: select()'s limit: it cannot wait on a file descriptor at or above this (FD_SETSIZE).
SELECT_FD_LIMIT: Final = 1024


if hasattr(selectors, "EpollSelector"):

    class FineTimeoutSelector(selectors.EpollSelector):
        """epoll, with timeouts to the microsecond.

        ``epoll_wait`` takes its timeout in whole milliseconds, rounded up: a timer due in 0.3 ms
        fires after 1 ms. A 1 kHz schedule then wakes 0.5-1 ms late every cycle, and any hiccup on
        top is a missed period. ``select()`` takes microseconds, and the epoll descriptor itself is
        readable while any descriptor it watches has an event: so a wait with a timeout is a
        ``select()`` on that one descriptor, then the events are taken with a zero timeout; a wait
        that timed out with nothing readable returns no events without asking epoll (what arrived
        meanwhile is taken on the loop's next turn, which follows at once). (Should the epoll
        descriptor be numbered past select()'s limit, the wait is epoll's own.)"""

        def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
            if timeout is not None and timeout > 0.0 and self.fileno() < SELECT_FD_LIMIT:
                readable, _, _ = select.select([self.fileno()], [], [], timeout)
                if not readable:
                    return []
                timeout = 0.0
            return super().select(timeout)

    def fine_selector() -> selectors.BaseSelector:
        """The event loop's selector: :class:`FineTimeoutSelector`."""
        return FineTimeoutSelector()
else:  # no epoll (not Linux): the platform's own

    def fine_selector() -> selectors.BaseSelector:
        """The event loop's selector: the platform's default (no epoll here)."""
        return selectors.DefaultSelector()


def new_event_loop() -> asyncio.AbstractEventLoop:
    """The daemon's event loop: asyncio's selector loop on :func:`fine_selector`."""
    return asyncio.SelectorEventLoop(fine_selector())


def run(main: Coroutine[Any, Any, T]) -> T:
    """``asyncio.run(main)`` on :func:`new_event_loop`."""
    with asyncio.Runner(loop_factory=new_event_loop) as runner:
        return runner.run(main)


def _release(waiter: asyncio.Future[None]) -> None:
    if not waiter.done():
        waiter.set_result(None)


class FixedRateSchedule:
    """Deadlines ``start + k * period``; a late cycle runs at once and whole missed periods are skipped
    and counted. Every cycle feeds the systemd watchdog, so only a loop that makes progress feeds it.

    ``late_cycles`` counts cycles that began after the next cycle was already due (a deadline miss);
    ``overruns`` counts the whole periods skipped because of them."""

    def __init__(self, period_s: float, clock: Callable[[], float], notifier: SystemdNotifier) -> None:
        self.period_s = period_s
        self.clock = clock
        self.notifier = notifier
        self.cycles = 0
        self.overruns = 0
        self.late_cycles = 0
        #: Cycles that ran before their deadline because fresh input arrived.
        self.early_cycles = 0
        self._next_deadline_s = 0.0
        #: When fresh input last arrived, and the opening of the slot a waiting cycle belongs to.
        self._fresh_s = -math.inf
        self._slot_opens_s = math.inf
        self._waiter: asyncio.Future[None] | None = None

    def restart(self, at_s: float) -> None:
        """The next cycle is due one period after ``at_s``."""
        self._next_deadline_s = at_s

    def wake(self) -> None:
        """Fresh input has arrived: the waiting cycle runs now if its slot has opened. Called on the
        event loop (a driver's receive path)."""
        now = self.clock()
        self._fresh_s = now
        waiter = self._waiter
        if waiter is not None and now > self._slot_opens_s:
            _release(waiter)

    async def wait_for_deadline(self) -> float:
        """Wait for the next cycle's time: its deadline, or fresh input within its slot; count and skip
        cycles that were missed. Returns the time."""
        slot_opens_s = self._next_deadline_s
        self._next_deadline_s += self.period_s
        delay = self._next_deadline_s - self.clock()
        if delay > 0.0:
            if self._fresh_s <= slot_opens_s:  # no fresh input in this slot yet
                await self._sleep_unless_woken(delay, slot_opens_s)
            if self._fresh_s > slot_opens_s:
                self.early_cycles += 1
        else:
            await asyncio.sleep(0)  # let the drivers run even when late
            if -delay > self.period_s:
                missed = int(-delay / self.period_s)
                self.late_cycles += 1
                self.overruns += missed
                self._next_deadline_s += missed * self.period_s
        self.cycles += 1
        now = self.clock()
        self.notifier.feed_watchdog(now)
        return now

    async def _sleep_unless_woken(self, delay_s: float, slot_opens_s: float) -> None:
        loop = asyncio.get_running_loop()
        waiter: asyncio.Future[None] = loop.create_future()
        timer = loop.call_later(delay_s, _release, waiter)
        self._waiter, self._slot_opens_s = waiter, slot_opens_s
        try:
            await waiter
        finally:
            self._waiter, self._slot_opens_s = None, math.inf
            timer.cancel()
