"""Live view benchmark: what serving Foxglove clients costs the daemon's control loop.

    python bench/bench_live.py [--seconds 15] [--clients 0 1 3]

The whole daemon (the embedded demo: the simulated ODrive rover on a virtual
CAN bus, recording to MCAP) tracks a long straight path once per phase, in
this one command: first with the live view off, then serving it with 0, 1
and 3 clients connected. The clients run in another process (as a laptop
would be another machine), each subscribed to every channel and reading
everything. The loop period is measured from the ``/wheels/command`` records
(stamped with the loop's own monotonic time, one per cycle) while tracking;
the period error is ``|period - 1/rate|``.

Target: p99 period error with 3 clients <= 1.1 x that with none, in the same run.
Prints figures, asserts nothing: the machine is shared, read the numbers with that in mind.
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import logging
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from service.cli import run_daemon
from service.config import CONFIG_DIR, DaemonConfig, parse_model

_CLIENTS = r"""
import asyncio, json, sys, websockets
port, n = int(sys.argv[1]), int(sys.argv[2])
counts = [0] * n
async def client(k):
    for _ in range(400):
        try:
            async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                                          max_size=None) as ws:
                while True:
                    body = json.loads(await ws.recv())
                    if body["op"] == "advertise":
                        break
                await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                    {"id": i + 1, "channelId": c["id"]} for i, c in enumerate(body["channels"])]}))
                print("subscribed", flush=True)
                try:
                    async for frame in ws:
                        counts[k] += isinstance(frame, bytes)
                except websockets.ConnectionClosed:
                    pass
                return
        except OSError:
            await asyncio.sleep(0.05)
async def main():
    await asyncio.gather(*(client(k) for k in range(n)))
    print(json.dumps(counts), flush=True)
asyncio.run(main())
"""


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


class PeriodObserver:
    """Keeps the loop time of every command sent while tracking."""

    def __init__(self) -> None:
        self.times_s: list[float] = []

    def write(self, topic: str, message: dict[str, Any], log_time_ns: int | None = None) -> None:
        if topic == "/wheels/command" and message.get("state") == "tracking":
            self.times_s.append(float(message["t_monotonic_s"]))

    def write_step(self, step: Any) -> None:
        pass

    @property
    def failed(self) -> object | None:
        return None


def phase(clients: int | None, seconds: float, logs: Path, channel: str) -> dict[str, Any]:
    """One daemon run; ``clients`` None: live view off."""
    port = _free_port()
    length_m = 0.8 * seconds
    data: dict[str, Any] = {
        "control": {"path": {"kind": "waypoints", "points": [[0.0, 0.0], [length_m, 0.0]], "v0_mps": 0.8}},
        "recorder": {"enabled": True, "directory": str(logs)},
        "sim": {"enabled": True},
        "can": {"channel": channel},
        "live": {"enabled": clients is not None, "host": "127.0.0.1", "port": port},
        "failsafe": {"startup_timeout_s": 20.0},
    }
    config = parse_model(DaemonConfig, data, "bench config")
    process = None
    if clients:
        process = subprocess.Popen([sys.executable, "-c", _CLIENTS, str(port), str(clients)],
                                   stdout=subprocess.PIPE, text=True)
    observer = PeriodObserver()

    async def main() -> Any:
        return await run_daemon(config, CONFIG_DIR, "bench", "bench config", observer=observer)

    summary = asyncio.run(main())
    received: list[int] = []
    if process is not None:
        out, _ = process.communicate(timeout=30)
        received = json.loads(out.strip().splitlines()[-1])
    period_s = 1.0 / config.control.rate_hz
    times = observer.times_s[50:]  # past the start
    errors = sorted(abs((b - a) - period_s) for a, b in itertools.pairwise(times))
    return {
        "clients": clients, "cycles": len(errors), "overruns": summary.overruns,
        "p50_ms": 1e3 * statistics.median(errors), "p99_ms": 1e3 * errors[int(0.99 * (len(errors) - 1))],
        "max_ms": 1e3 * errors[-1], "received": received,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=15.0, help="tracking time per phase (about)")
    parser.add_argument("--clients", type=int, nargs="+", default=[0, 1, 3])
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    logging.getLogger("neurotrack").setLevel(logging.WARNING)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        started = time.perf_counter()
        for n, clients in enumerate([None, *args.clients]):
            rows.append(phase(clients, args.seconds, Path(tmp) / f"logs{n}", f"bench-live-{n}"))
        wall_s = time.perf_counter() - started
    base = next(r for r in rows if r["clients"] == 0)
    print(f"control loop period error while tracking (100 Hz), {wall_s:.0f} s in all:")
    print(f"{'live view':22s} {'cycles':>7s} {'p50 ms':>8s} {'p99 ms':>8s} {'max ms':>8s} {'overruns':>9s} "
          f"{'p99 / 0 clients':>16s}  messages received per client")
    for row in rows:
        name = "off" if row["clients"] is None else f"on, {row['clients']} client(s)"
        print(f"{name:22s} {row['cycles']:7d} {row['p50_ms']:8.3f} {row['p99_ms']:8.3f} {row['max_ms']:8.3f} "
              f"{row['overruns']:9d} {row['p99_ms'] / base['p99_ms']:16.2f}  {row['received']}")
    three = next((r for r in rows if r["clients"] == 3), None)
    if three is not None:
        print(f"target: p99 with 3 clients / p99 with none = {three['p99_ms'] / base['p99_ms']:.2f} (<= 1.1)")


if __name__ == "__main__":
    main()
