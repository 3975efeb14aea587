"""The whole daemon and the simulated rover as two processes on a real SocketCAN bus (vcan0):
`neurotrack sim` on one side, `neurotrack run --config ...` on the other, as on a bench.

Runs under ``tests/vcan/run_in_vm.sh``; Python in that guest is several times slower
than on a host, so timeouts are only guards and every check is about behaviour.
"""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import pytest

from service.recording.review import load_run

CHANNEL = "vcan0"

pytestmark = [
    pytest.mark.vcan,
    pytest.mark.skipif(not Path(f"/sys/class/net/{CHANNEL}").exists(),
                       reason=f"no {CHANNEL} interface (tests/vcan/run_in_vm.sh provides one)"),
]


def test_daemon_tracks_a_path_against_the_simulator_process_and_logs_it(tmp_path: Path) -> None:
    config = tmp_path / "bench.yaml"
    # The guest emulates its CPUs (no KVM): every process runs several times slower
    # and can stall for a moment, so the rates are low and the liveness limits
    # lenient. Corners and smoothness are judged by the in-process tests.
    config.write_text(f"""
control:
  rate_hz: 20
  path: {{kind: waypoints, points: [[0.0, 0.0], [1.5, 0.0], [3.0, 0.8]], v0_mps: 0.4}}
  goal_tolerance_m: 0.25
can: {{interface: socketcan, channel: {CHANNEL}, left: {{node_id: 2}}, right: {{node_id: 3, direction: -1}},
       heartbeat_timeout_s: 3.0}}
failsafe: {{startup_timeout_s: 60, pose_stale_s: 3.0, wheel_follow_time_s: 3.0}}
recorder: {{directory: {tmp_path / "logs"}}}
""")
    sim_log = (tmp_path / "sim.log").open("w")
    simulator = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "sim", "--can-interface", "socketcan", "--can-channel", CHANNEL,
         "--left-node-id", "2", "--right-node-id", "3", "--motor-time-constant-s", "0.05",
         "--plant-rate-hz", "100", "--encoder-rate-hz", "50", "--watchdog-timeout-s", "2.0"],
        stdout=sim_log, stderr=subprocess.STDOUT)
    try:
        daemon = subprocess.run([sys.executable, "-m", "service.cli", "run", "--config", str(config)],
                                capture_output=True, text=True, timeout=600)
    finally:
        simulator.send_signal(signal.SIGTERM)
        simulator.wait(timeout=60)
        sim_log.close()
    output = daemon.stdout + daemon.stderr
    assert daemon.returncode == 0, output
    assert "run ended: path finished" in output
    logs = sorted((tmp_path / "logs").glob("*.mcap"))
    assert logs, output
    run_log = load_run(logs)
    assert run_log.steps and run_log.failsafes == []
    assert [event.to_state for event in run_log.states] == ["waiting", "arming", "tracking", "stopping", "idle"]
    last = run_log.steps[-1]
    assert abs(last.pose.x_m - 3.0) < 0.3 and abs(last.pose.y_m - 0.8) < 0.3
