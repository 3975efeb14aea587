"""The control loop's fixed-rate schedule on a real event loop and the real monotonic clock.

Only orderings that a loaded machine cannot break are asserted: a cycle never runs before its slot
opens, a woken cycle runs before its deadline when its deadline is far away, a cycle the loop was
kept from is counted as late.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from typing import Any

import pytest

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


# --- the daemon's event loop: epoll with microsecond timeouts ----------------------------------------------


def test_the_fine_selector_waits_with_the_timeout_as_given_and_still_reports_every_event(
        monkeypatch: pytest.MonkeyPatch) -> None:
    import select
    import selectors
    import socket

    from service import schedule as schedule_module

    waits: list[float | None] = []
    real_select = select.select

    def spy(r: Any, w: Any, x: Any, timeout: float | None = None) -> Any:
        waits.append(timeout)
        return real_select(r, w, x, timeout)

    selector = schedule_module.fine_selector()
    a, b = socket.socketpair()
    try:
        key = selector.register(a, selectors.EVENT_READ, "the socket")
        monkeypatch.setattr(select, "select", spy)
        assert selector.select(0.0003) == []  # nothing to read: the wait ends by its timeout
        assert waits == [0.0003]  # handed on as it is, not rounded up to epoll's whole milliseconds
        b.send(b"x")
        assert selector.select(5.0) == [(key, selectors.EVENT_READ)]
        assert selector.select(0) == [(key, selectors.EVENT_READ)]  # level-triggered, as epoll's own
        assert waits == [0.0003, 5.0]  # a zero timeout is epoll's own poll
    finally:
        selector.close()
        a.close()
        b.close()


def test_the_daemon_loop_runs_timers_sockets_and_cancellation() -> None:
    from service import schedule as schedule_module

    async def main() -> list[str]:
        seen: list[str] = []
        loop = asyncio.get_running_loop()
        fired = loop.create_future()
        loop.call_later(0.0005, fired.set_result, "timer")
        seen.append(await fired)
        reader, writer = await asyncio.open_connection(*await _echo_server())
        writer.write(b"ping\n")
        seen.append((await reader.readline()).decode().strip())
        writer.close()
        sleeper = asyncio.create_task(asyncio.sleep(10.0))
        await asyncio.sleep(0)
        sleeper.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await sleeper
        seen.append("cancelled" if sleeper.cancelled() else "not cancelled")
        return seen

    assert schedule_module.run(main()) == ["timer", "ping", "cancelled"]


async def _echo_server() -> tuple[str, int]:
    async def echo(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writer.write(await reader.readline())
        await writer.drain()
        writer.close()

    server = await asyncio.start_server(echo, "127.0.0.1", 0)
    host, port = server.sockets[0].getsockname()[:2]
    return host, port
