"""The control loop's clock: an absolute, drift-free monotonic schedule that counts what it misses."""

from __future__ import annotations

import asyncio
from collections.abc import Callable

from service.systemd import SystemdNotifier


class FixedRateSchedule:
    """Deadlines ``start + k * period``; a late cycle runs at once and whole missed periods are skipped
    and counted. Every cycle feeds the systemd watchdog, so only a loop that makes progress feeds it."""

    def __init__(self, period_s: float, clock: Callable[[], float], notifier: SystemdNotifier) -> None:
        self.period_s = period_s
        self.clock = clock
        self.notifier = notifier
        self.cycles = 0
        self.overruns = 0
        self._next_deadline_s = 0.0

    def restart(self, at_s: float) -> None:
        """The next cycle is due one period after ``at_s``."""
        self._next_deadline_s = at_s

    async def wait_for_deadline(self) -> float:
        """Sleep to the next absolute deadline; count and skip cycles that were missed. Returns the time."""
        self._next_deadline_s += self.period_s
        now = self.clock()
        delay = self._next_deadline_s - now
        if delay > 0.0:
            await asyncio.sleep(delay)
        else:
            await asyncio.sleep(0)  # let the drivers run even when late
            if -delay > self.period_s:
                missed = int(-delay / self.period_s)
                self.overruns += missed
                self._next_deadline_s += missed * self.period_s
        self.cycles += 1
        now = self.clock()
        self.notifier.feed_watchdog(now)
        return now
