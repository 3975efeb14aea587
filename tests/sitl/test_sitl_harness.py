"""The harness itself: a fresh SITL boots, then runs at real time."""

from __future__ import annotations

import time

from tests.sitl.conftest import Sitl


def test_a_fresh_vehicle_runs_at_real_time(sitl: Sitl) -> None:
    link = sitl.observer()
    try:
        seen: list[tuple[float, int]] = []  # (wall clock, autopilot clock) of each heartbeat-borne SYSTEM_TIME
        end = time.monotonic() + 5.0
        while time.monotonic() < end:
            message = link.recv_match(type="SYSTEM_TIME", blocking=True, timeout=0.5)
            if message is not None:
                seen.append((time.monotonic(), message.time_boot_ms))
        # Skip what was queued before this loop read it, then compare the two clocks.
        settled = [entry for entry in seen if entry[0] > seen[0][0] + 1.0]
        assert len(settled) >= 2, seen
        wall_s = settled[-1][0] - settled[0][0]
        autopilot_s = (settled[-1][1] - settled[0][1]) / 1000.0
        # Real time, not speedup 20 (a wide margin: the machine is shared).
        assert 0.5 * wall_s < autopilot_s < 2.0 * wall_s + 0.5, (wall_s, autopilot_s)
    finally:
        link.close()
