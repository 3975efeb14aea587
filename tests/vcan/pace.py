"""How fast this machine runs the project right now, for margins that hold on a loaded machine.

The vcan suite runs in a guest whose Python is several times slower than a host's, and the
machine may be shared. Rather than fixed timeouts, the suite measures the cost of one thing it
does anyway (starting a Python process that imports the daemon) and scales its guards and the
daemon's liveness limits from that: a guest twice as slow gets twice the margins.
"""

from __future__ import annotations

import functools
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


@functools.cache
def startup_s() -> float:
    """Wall time to start Python and import the daemon and its CAN stack (best of two)."""
    best = float("inf")
    for _ in range(2):
        started = time.monotonic()
        subprocess.run([sys.executable, "-c", "import service.cli, service.runtime, drivers.odrive, can, cantools"],
                       cwd=REPO, check=True, timeout=600)
        best = min(best, time.monotonic() - started)
    return best


def guard_s(minimum_s: float = 60.0) -> float:
    """A guard for waiting on something that should happen (forty start-ups' worth)."""
    return max(minimum_s, 40.0 * startup_s())


def liveness_s(minimum_s: float) -> float:
    """A liveness limit for the daemon under test (heartbeat, stale pose, receive lag):
    two start-ups' worth, never below ``minimum_s``."""
    return max(minimum_s, 2.0 * startup_s())
