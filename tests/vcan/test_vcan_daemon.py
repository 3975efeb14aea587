"""The whole daemon and the simulated rover as two processes on a real SocketCAN bus (vcan0):
`neurotrack sim` on one side, `neurotrack run --config ...` on the other, as on a bench.

Runs under ``tests/vcan/run_in_vm.sh``; Python in that guest is several times slower
than on a host and the machine may be shared, so every guard and the daemon's liveness
limits are scaled from the guest's measured speed (tests/vcan/pace.py), and every check is
about behaviour: what ended the run, what was commanded, what was recorded.
"""

from __future__ import annotations

import itertools
import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from service.recording import channels
from service.recording.review import load_run
from tests.vcan.pace import REPO, guard_s, liveness_s

CHANNEL = "vcan0"
MAX_ACCEL_MPS2 = 1.0
MAX_ANG_ACCEL_RADPS2 = 3.0

pytestmark = [
    pytest.mark.vcan,
    pytest.mark.skipif(not Path(f"/sys/class/net/{CHANNEL}").exists(),
                       reason=f"no {CHANNEL} interface (tests/vcan/run_in_vm.sh provides one)"),
]


def bench_config(tmp_path: Path, points: str = "[[0.0, 0.0], [1.5, 0.0], [3.0, 0.8]]") -> Path:
    """The guest emulates its CPUs (no KVM): the rates are low and the liveness limits scaled
    from its measured speed. Corners and smoothness are judged by the in-process tests."""
    stale_s = liveness_s(3.0)
    config = tmp_path / "bench.yaml"
    config.write_text(f"""
rover: {{limits: {{max_speed_mps: 1.0, max_turn_rate_radps: 2.0, max_wheel_speed_mps: 1.5,
                  max_accel_mps2: {MAX_ACCEL_MPS2}, max_ang_accel_radps2: {MAX_ANG_ACCEL_RADPS2}}}}}
control:
  rate_hz: 20
  path: {{kind: waypoints, points: {points}, v0_mps: 0.4}}
  goal_tolerance_m: 0.25
can: {{interface: socketcan, channel: {CHANNEL}, left: {{node_id: 2}}, right: {{node_id: 3, direction: -1}},
       heartbeat_timeout_s: {stale_s}, max_receive_lag_s: {liveness_s(1.0)}, arm_timeout_s: {guard_s(20.0)}}}
failsafe: {{startup_timeout_s: {guard_s()}, pose_stale_s: {stale_s}, pose_hold_s: {0.3 * stale_s},
           wheel_follow_time_s: {stale_s}}}
recorder: {{directory: {tmp_path / "logs"}}}
""")
    return config


@contextmanager
def simulator(tmp_path: Path) -> Iterator[subprocess.Popen[bytes]]:
    with (tmp_path / "sim.log").open("w") as sim_log:
        process = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "sim", "--can-interface", "socketcan", "--can-channel", CHANNEL,
             "--left-node-id", "2", "--right-node-id", "3", "--motor-time-constant-s", "0.05",
             "--plant-rate-hz", "100", "--encoder-rate-hz", "25", "--watchdog-timeout-s", str(liveness_s(2.0))],
            cwd=REPO, stdout=sim_log, stderr=subprocess.STDOUT)
    try:
        yield process
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(timeout=guard_s())
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


def start_daemon(config: Path) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "service.cli", "run", "--config", str(config)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def wait_for_line(process: subprocess.Popen[str], needle: str, lines: list[str]) -> None:
    assert process.stdout is not None
    deadline = time.monotonic() + guard_s()
    for line in process.stdout:
        lines.append(line)
        if needle in line:
            return
        if time.monotonic() > deadline:
            break
    raise AssertionError(f"{needle!r} never came:\n{''.join(lines)[-4000:]}")


def finish(process: subprocess.Popen[str], lines: list[str]) -> str:
    out, _ = process.communicate(timeout=guard_s())
    return "".join(lines) + out


def recorded(tmp_path: Path) -> dict[str, list[dict[str, Any]]]:
    topics: dict[str, list[dict[str, Any]]] = {}
    for path in sorted((tmp_path / "logs").glob("*.mcap")):
        with path.open("rb") as file:
            for _, channel, message in make_reader(file).iter_messages():
                topics.setdefault(channel.topic, []).append(json.loads(message.data))
    return topics


def assert_every_exit_decelerates_within_the_limits(log: dict[str, list[dict[str, Any]]]) -> None:
    commands = log["/wheels/command"]
    for previous, command in itertools.pairwise(commands):
        dt_s = command["t_monotonic_s"] - previous["t_monotonic_s"]
        assert abs(command["v_mps"] - previous["v_mps"]) <= MAX_ACCEL_MPS2 * dt_s + 1e-9, (previous, command)
        assert abs(command["w_radps"] - previous["w_radps"]) <= MAX_ANG_ACCEL_RADPS2 * dt_s + 1e-9
    assert commands[-1]["v_mps"] == 0.0 and commands[-1]["w_radps"] == 0.0


def test_daemon_tracks_a_path_against_the_simulator_process_and_logs_it(tmp_path: Path) -> None:
    config = bench_config(tmp_path)
    with simulator(tmp_path):
        daemon = subprocess.run([sys.executable, "-m", "service.cli", "run", "--config", str(config)],
                                capture_output=True, text=True, timeout=10.0 * guard_s(), cwd=REPO)
    output = daemon.stdout + daemon.stderr
    assert daemon.returncode == 0, output
    assert "run ended: path finished" in output
    assert "CAN receive lag (kernel timestamp to handling): max" in output
    logs = sorted((tmp_path / "logs").glob("*.mcap"))
    assert logs, output
    run_log = load_run(logs)
    assert run_log.steps and run_log.failsafes == []
    assert [event.to_state for event in run_log.states] == ["waiting", "arming", "tracking", "stopping", "idle"]
    # Review keeps counts, not steps: the last step's pose is read from the log itself.
    last_pose = recorded(tmp_path)["/tracker/step"][-1]["pose"]
    assert abs(last_pose["x_m"] - 3.0) < 0.3 and abs(last_pose["y_m"] - 0.8) < 0.3
    summary = run_log.summaries[-1]
    assert summary["receive_lag_max_s"] >= 0.0 and summary["receive_lag_limit_s"] == liveness_s(1.0)
    # Every received frame carries its measured lag.
    frames = [frame for batch in recorded(tmp_path)["/can/rx"] for frame in channels.raw_records(batch, "/can/rx")]
    assert frames and all("lag_s" in frame for frame in frames)


def test_an_interface_going_down_is_a_can_fault_and_the_rover_stops(tmp_path: Path) -> None:
    config = bench_config(tmp_path, points="[[0.0, 0.0], [6.0, 0.0]]")
    lines: list[str] = []
    with simulator(tmp_path):
        daemon = start_daemon(config)
        try:
            wait_for_line(daemon, "-> tracking", lines)
            wait_for_line(daemon, "tracking t=", lines)  # moving: the first progress line
            subprocess.run(["ip", "link", "set", CHANNEL, "down"], check=True)
            try:
                time.sleep(2.8)
            finally:
                subprocess.run(["ip", "link", "set", CHANNEL, "up"], check=True)
            output = finish(daemon, lines)
        finally:
            if daemon.poll() is None:
                daemon.kill()
    assert daemon.returncode == 1, output
    assert f"CAN {CHANNEL} is down since" in output
    log = recorded(tmp_path)
    causes = [event["cause"] for event in log["/failsafe"]]
    assert any(f"CAN {CHANNEL} is down since" in cause for cause in causes), causes
    assert log["/summary"][-1]["exit_code"] == 1
    assert log["/state"][-1]["to_state"] == "idle"
    assert_every_exit_decelerates_within_the_limits(log)
    # Odometry did not take the positions after the outage as a fresh start: the run stopped on
    # the CAN fault, and the pose never jumped back toward the start.
    xs = [step["pose"]["x_m"] for step in log["/tracker/step"]]
    assert all(b >= a - 0.05 for a, b in itertools.pairwise(xs)), "the pose jumped back"


def test_a_killed_simulator_freezes_the_pose_and_the_commands_never_grow(tmp_path: Path) -> None:
    config = bench_config(tmp_path, points="[[0.0, 0.0], [6.0, 0.0]]")
    lines: list[str] = []
    with simulator(tmp_path) as sim:
        daemon = start_daemon(config)
        try:
            wait_for_line(daemon, "-> tracking", lines)
            wait_for_line(daemon, "tracking t=", lines)
            sim.kill()
            sim.wait()
            output = finish(daemon, lines)
        finally:
            if daemon.poll() is None:
                daemon.kill()
    assert daemon.returncode == 1, output
    log = recorded(tmp_path)
    causes = [event["cause"] for event in log["/failsafe"]]
    assert any("pose stale" in cause or "no heartbeat" in cause for cause in causes), causes
    assert_every_exit_decelerates_within_the_limits(log)
    frozen_at = max(step["pose_measured_monotonic_s"] for step in log["/tracker/step"])
    hold_s = 0.3 * liveness_s(3.0)
    after = [c for c in log["/wheels/command"] if c["t_monotonic_s"] > frozen_at + hold_s + 0.1]
    assert after, "no command after the pose froze"
    for previous, command in itertools.pairwise(after):
        assert abs(command["v_mps"]) <= abs(previous["v_mps"]) + 1e-9, (previous, command)
