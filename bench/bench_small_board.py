"""The small-board check of the daemon on a real kernel's vcan: does it keep up with two ODrives?

Two ODrives at 100 Hz encoder estimates and 10 Hz heartbeats put 220 frames/s on the bus. This
runs ``neurotrack sim`` (the simulated ODrive rover, its own process) and ``neurotrack run`` (the
daemon, 100 Hz, recording on) on ``vcan0`` for ``--seconds`` of tracking an endless circle, and
prints from the daemon's own MCAP log and ``/proc``:

- the frames the daemon handled per second, and their receive lag (kernel timestamp to handling,
  the ``lag_s`` of every ``/can/rx`` frame) p50/p99/max: target p99 < 20 ms;
- its tracking cycles per second (against the 100 it is asked for);
- its CPU as a fraction of one core.

With ``--in-vm`` it boots the Debian kernel under QEMU as ``tests/vcan/run_in_vm.sh`` does (no
KVM: emulated CPUs, Python several times slower than on this host, a stand-in for a small board)
and runs itself there; it first times a fixed pure-Python workload on the host and again in the
guest, and prints how much slower the guest is. Without it, it needs a ``vcan0`` here.

    python bench/bench_small_board.py --in-vm [--seconds 20] | cat

(Through a pipe, as ``make vcan`` runs the suite: redirected straight into a file, the guest's
console output was written over itself.)
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import yaml

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from bench.bench_daemon import circle_path, percentile, pid_cpu_s  # noqa: E402

CHANNEL = "vcan0"


def python_workload_s() -> float:
    """A fixed pure-Python workload (the scalar runner on paper-discrete), best of 3: the ratio of
    the guest's time to the host's is how much slower the guest runs the daemon's kind of code."""
    from service.scenarios import shipped_scenario
    from sim.scenario import run_scenario

    best = math.inf
    for _ in range(3):
        started = time.perf_counter()
        run_scenario(shipped_scenario("paper-discrete"))
        best = min(best, time.perf_counter() - started)
    return best


def daemon_config(directory: Path) -> Path:
    config = {
        "rover": {"limits": {"max_speed_mps": 1.0, "max_turn_rate_radps": 2.0, "max_wheel_speed_mps": 1.5,
                             "max_accel_mps2": 1.0, "max_ang_accel_radps2": 3.0}},
        "control": {"rate_hz": 100.0, "path": circle_path()},
        # Liveness limits far above the target: the figures, not a failsafe, are to say how it keeps up.
        "can": {"interface": "socketcan", "channel": CHANNEL, "left": {"node_id": 2},
                "right": {"node_id": 3, "direction": -1}, "heartbeat_timeout_s": 5.0, "max_receive_lag_s": 2.0,
                "arm_timeout_s": 60.0},
        "failsafe": {"startup_timeout_s": 120.0, "pose_stale_s": 5.0, "pose_hold_s": 1.5,
                     "wheel_follow_time_s": 5.0},
        "recorder": {"directory": str(directory / "logs")},
        "sim": {"enabled": False},
        "live": {"enabled": False},
    }
    path = directory / "small-board.yaml"
    path.write_text(yaml.safe_dump(config))
    return path


def read_log(directory: Path) -> dict[str, list[dict[str, Any]]]:
    from mcap.reader import make_reader

    from service.recording import channels

    topics: dict[str, list[dict[str, Any]]] = {}
    for path in sorted((directory / "logs").glob("*.mcap")):
        with path.open("rb") as file:
            for _, channel, message in make_reader(file).iter_messages(topics=["/can/rx", "/state", "/tracker/step"]):
                data = json.loads(message.data)
                data["log_time_ns"] = message.log_time
                records = channels.raw_records(data, channel.topic) if channel.topic == "/can/rx" else [data]
                topics.setdefault(channel.topic, []).extend(records)
    return topics


def inside(seconds: float) -> dict[str, Any]:
    """Run the simulator and the daemon here, on vcan0; the figures of the tracking window."""
    directory = Path(tempfile.mkdtemp(prefix="small-board-"))
    config = daemon_config(directory)
    sim = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "sim", "--can-interface", "socketcan", "--can-channel", CHANNEL,
         "--left-node-id", "2", "--right-node-id", "3", "--encoder-rate-hz", "100",
         "--heartbeat-rate-hz", "10", "--plant-rate-hz", "100", "--watchdog-timeout-s", "5"],
        cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    daemon = subprocess.Popen([sys.executable, "-m", "service.cli", "run", "--config", str(config)], cwd=REPO,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    # The daemon's output, read on a thread (so that it never blocks on a full pipe): its log line
    # "state arming -> tracking" says when the window can begin.
    lines: list[str] = []
    tracking = threading.Event()

    def read_output() -> None:
        assert daemon.stdout is not None
        for line in daemon.stdout:
            lines.append(line)
            if "-> tracking" in line:
                tracking.set()

    reader = threading.Thread(target=read_output, daemon=True)
    reader.start()
    samples: list[tuple[float, float]] = []  # (monotonic s, daemon CPU s)
    try:
        # Start-up in the guest takes tens of seconds; the window is taken from the log afterwards
        # (from 2 s after tracking began), the CPU from the samples within it.
        deadline = time.monotonic() + 180.0
        while not tracking.wait(0.5) and daemon.poll() is None and time.monotonic() < deadline:
            pass
        end = time.monotonic() + 4.0 + seconds  # the window ends 2 s + seconds after tracking began
        while tracking.is_set() and daemon.poll() is None and time.monotonic() < end:
            samples.append((time.monotonic(), pid_cpu_s(daemon.pid)))
            time.sleep(0.25)
    finally:
        for process in (daemon, sim):
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)
        daemon.wait(timeout=120)
        sim.wait(timeout=60)
        reader.join(timeout=10)
    output = "".join(lines)
    log = read_log(directory)
    state = next((s for s in log.get("/state", []) if s.get("to_state") == "tracking"), None)
    if state is None:
        return {"error": "the daemon never began tracking", "output": output[-3000:]}
    began = state["t_monotonic_s"]
    t0, t1 = began + 2.0, began + 2.0 + seconds
    log0_ns = state["log_time_ns"] + 2_000_000_000
    frames = [f for f in log.get("/can/rx", []) if t0 <= f["t_monotonic_s"] < t1]
    lags_ms = [1000.0 * f["lag_s"] for f in frames]
    steps = [s for s in log.get("/tracker/step", []) if 0 <= s["log_time_ns"] - log0_ns < seconds * 1e9]
    window = [(t, c) for t, c in samples if t0 <= t <= t1]
    cpu = (window[-1][1] - window[0][1]) / (window[-1][0] - window[0][0]) if len(window) > 1 else math.nan
    ended = [s for s in log.get("/state", []) if s["t_monotonic_s"] < t1 and s.get("to_state") != "tracking"
             and s["t_monotonic_s"] > began]
    shutil.rmtree(directory, ignore_errors=True)
    return {"seconds": t1 - t0, "frames_per_s": len(frames) / seconds, "lag_p50_ms": percentile(lags_ms, 0.5),
            "lag_p99_ms": percentile(lags_ms, 0.99), "lag_max_ms": max(lags_ms, default=math.nan),
            "cycles_per_s": len(steps) / seconds, "cpu_fraction": cpu,
            "left_tracking": [f"{s['to_state']}: {s.get('reason', '')}" for s in ended]}


def print_figures(figures: dict[str, Any], slower: float | None) -> None:
    """The figures, in short lines (the guest's serial console wraps long ones)."""
    if "error" in figures:
        print(f"small-board check: {figures['error']}\n{figures['output']}")
        return
    print("small-board check: the daemon at 100 Hz, recording on,")
    print("against the simulated ODrive rover on vcan0,")
    print(f"over {figures['seconds']:.0f} s of tracking, {'in the guest' if slower else 'on this host'}")
    if slower:
        print(f"  guest: pure Python {slower:.1f}x slower than the host")
    print(f"  frames handled  {figures['frames_per_s']:7.1f}/s of 220 sent")
    print(f"  receive lag p50 {figures['lag_p50_ms']:7.2f} ms")
    print(f"  receive lag p99 {figures['lag_p99_ms']:7.2f} ms (target < 20 ms: "
          f"{'met' if figures['lag_p99_ms'] < 20.0 else 'missed'})")
    print(f"  receive lag max {figures['lag_max_ms']:7.2f} ms")
    print(f"  cycles          {figures['cycles_per_s']:7.1f}/s of 100")
    print(f"  daemon CPU      {100.0 * figures['cpu_fraction']:7.1f} % of a core")
    for left in figures["left_tracking"]:
        print(f"  left tracking: {left[:50]}")


def in_vm(seconds: float) -> int:
    """Boot the VM of the vcan suite (tests/vcan/run_in_vm.sh: it checks its tools and says what is
    missing) and run this bench in it, with the host's time of the fixed workload."""
    host_s = python_workload_s()
    command = (f"{shlex.quote(sys.executable)} bench/bench_small_board.py --seconds {seconds} "
               f"--host-workload-s {host_s}")
    print("then the daemon's start-up in the guest: about a minute", file=sys.stderr)
    return subprocess.run(["bash", str(REPO / "tests" / "vcan" / "run_in_vm.sh")],
                          env={**os.environ, "NEUROTRACK_PYTHON": sys.executable, "NEUROTRACK_VM_COMMAND": command},
                          ).returncode


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=20.0, help="of tracking measured (default 20)")
    parser.add_argument("--in-vm", action="store_true", help="boot the Debian kernel under QEMU and run there")
    parser.add_argument("--host-workload-s", type=float, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.in_vm:
        return in_vm(args.seconds)
    if not Path(f"/sys/class/net/{CHANNEL}").exists():
        print(f"bench_small_board: no {CHANNEL} here; run with --in-vm (a real kernel's vcan under QEMU)",
              file=sys.stderr)
        return 2
    slower = python_workload_s() / args.host_workload_s if args.host_workload_s else None
    print_figures(inside(args.seconds), slower)
    return 0


if __name__ == "__main__":
    sys.exit(main())
