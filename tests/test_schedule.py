"""The control loop's fixed-rate schedule on a real event loop and the real monotonic clock.

Only orderings that a loaded machine cannot break are asserted: a cycle never runs before its slot
opens, a woken cycle runs before its deadline when its deadline is far away, a cycle the loop was
kept from is counted as late.
"""

from __future__ import annotations

import asyncio
import contextlib
import time

from service.schedule import FixedRateSchedule
from service.systemd import SystemdNotifier

#: Tolerance for the event loop's timer resolution (a timer may fire this much early).
TIMER_SLACK_S = 1e-3


def schedule(period_s: float) -> FixedRateSchedule:
    return FixedRateSchedule(period_s, time.monotonic, SystemdNotifier({}))


def test_without_fresh_input_every_cycle_waits_for_its_deadline() -> None:
    async def scenario() -> list[tuple[float, float]]:
        sched = schedule(0.02)
        start = time.monotonic()
        sched.restart(start)
        return [(await sched.wait_for_deadline(), start + k * 0.02) for k in range(1, 6)]

    for ran_s, deadline_s in asyncio.run(scenario()):
        assert ran_s >= deadline_s - TIMER_SLACK_S


def test_fresh_input_runs_the_cycle_at_once_but_input_from_before_a_slot_does_not_count_for_it() -> None:
    period_s = 0.5

    async def scenario() -> tuple[float, float, float, float, FixedRateSchedule]:
        sched = schedule(period_s)
        start = time.monotonic()
        sched.restart(start)
        loop = asyncio.get_running_loop()
        loop.call_later(0.01, sched.wake)
        first = await sched.wait_for_deadline()
        sched.wake()  # still in the first slot: it must not run the second cycle early
        second = await sched.wait_for_deadline()
        loop.call_later(0.01, sched.wake)  # within the third slot
        third = await sched.wait_for_deadline()
        return start, first, second, third, sched

    start, first, second, third, sched = asyncio.run(scenario())
    assert first < start + period_s  # woken: it did not wait for its deadline
    # Input from the slot before is no trigger: had it run the cycle at its slot's opening, every
    # later pose would come one slot late.
    assert second >= start + 2 * period_s - TIMER_SLACK_S
    assert third < start + 3 * period_s
    assert sched.cycles == 3 and sched.early_cycles == 2 and sched.late_cycles == 0


def test_input_that_came_while_the_cycle_ran_still_counts_for_the_next_one() -> None:
    async def scenario() -> tuple[float, float, FixedRateSchedule]:
        sched = schedule(0.5)
        start = time.monotonic()
        sched.restart(start)
        sched.wake()  # before the wait: not lost
        return start, await sched.wait_for_deadline(), sched

    start, ran, sched = asyncio.run(scenario())
    assert ran < start + 0.5
    assert sched.early_cycles == 1


def test_a_loop_held_up_for_several_periods_counts_one_late_cycle_and_the_skipped_periods() -> None:
    period_s = 0.01

    async def scenario() -> FixedRateSchedule:
        sched = schedule(period_s)
        sched.restart(time.monotonic())
        await sched.wait_for_deadline()
        time.sleep(5 * period_s)  # noqa: ASYNC251  # the loop is blocked on purpose: the next deadlines pass
        await sched.wait_for_deadline()
        return sched

    sched = asyncio.run(scenario())
    assert sched.late_cycles >= 1
    assert sched.overruns >= 3
    assert sched.cycles == 2


def test_a_cancelled_wait_leaves_the_schedule_usable() -> None:
    async def scenario() -> tuple[float, float, FixedRateSchedule]:
        sched = schedule(10.0)
        start = time.monotonic()
        sched.restart(start)
        task = asyncio.create_task(sched.wait_for_deadline())
        await asyncio.sleep(0.01)
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        sched.restart(time.monotonic())
        asyncio.get_running_loop().call_later(0.01, sched.wake)
        return start, await sched.wait_for_deadline(), sched

    start, ran, sched = asyncio.run(scenario())
    assert ran < start + 10.0
    assert sched.cycles == 1
