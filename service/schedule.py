"""The control loop's clock: an absolute, drift-free monotonic schedule that counts what it misses.

Cycle ``k`` owns the slot ``(start + (k-1)·period, start + k·period]`` and runs once in it: at the
slot's end (its deadline) or, when the schedule is told of fresh input (:meth:`FixedRateSchedule.wake`,
a new pose), as soon as that input arrives within the slot. Reacting to a fresh pose takes the wait
for the next tick out of the pose-to-wheel latency; the rate stays the fixed one, one cycle per slot,
and the controller integrates with the measured time between cycles anyway.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable

from service.systemd import SystemdNotifier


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
        self._fresh = False
        self._waiter: asyncio.Future[None] | None = None

    def restart(self, at_s: float) -> None:
        """The next cycle is due one period after ``at_s``."""
        self._next_deadline_s = at_s

    def wake(self) -> None:
        """Fresh input has arrived: the next cycle may run now, once its slot has opened.
        Called on the event loop (a driver's receive path)."""
        self._fresh = True
        waiter = self._waiter
        if waiter is not None:
            _release(waiter)

    async def wait_for_deadline(self) -> float:
        """Wait for the next cycle's time: its deadline, or fresh input within its slot; count and skip
        cycles that were missed. Returns the time."""
        slot_opens_s = self._next_deadline_s
        self._next_deadline_s += self.period_s
        delay = self._next_deadline_s - self.clock()
        if delay > 0.0:
            if not self._fresh:
                await self._sleep_unless_woken(delay)
            if self._fresh:
                self.early_cycles += 1
                early_s = slot_opens_s - self.clock()
                if early_s > 0.0:
                    await asyncio.sleep(early_s)  # the last cycle ran early: never two in one slot
        else:
            await asyncio.sleep(0)  # let the drivers run even when late
            if -delay > self.period_s:
                missed = int(-delay / self.period_s)
                self.late_cycles += 1
                self.overruns += missed
                self._next_deadline_s += missed * self.period_s
        self._fresh = False
        self.cycles += 1
        now = self.clock()
        self.notifier.feed_watchdog(now)
        return now

    async def _sleep_unless_woken(self, delay_s: float) -> None:
        loop = asyncio.get_running_loop()
        waiter: asyncio.Future[None] = loop.create_future()
        timer = loop.call_later(delay_s, _release, waiter)
        self._waiter = waiter
        try:
            await waiter
        finally:
            self._waiter = None
            timer.cancel()
