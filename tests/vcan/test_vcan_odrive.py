"""The ODrive driver and the simulated rover as two processes on a real SocketCAN bus (vcan0).

Needs a kernel with vcan: ``tests/vcan/run_in_vm.sh`` boots one under QEMU and runs
``pytest -m vcan tests/vcan`` inside it. Python in that guest is several times slower
than on a host, so the timeouts here are only guards, scaled from the guest's measured
speed (tests/vcan/pace.py); every check is about behaviour.
"""

from __future__ import annotations

import asyncio
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Coroutine, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from drivers.odrive import AxisConfig, AxisState, OdriveCanLink, OdriveWheels, WheelOdometry
from service.tracking.types import DriveCommand, Pose2D, Twist2D, WheelSpeeds
from tests.vcan.pace import guard_s, liveness_s

REPO = Path(__file__).resolve().parents[2]
DBC_PATH = REPO / "config" / "odrive_cansimple.dbc"
CHANNEL = "vcan0"
WHEEL_RADIUS_M = 0.1
TRACK_WIDTH_M = 0.5
GEAR_RATIO = 2.0
LEFT = AxisConfig(node_id=4, direction=1)
RIGHT = AxisConfig(node_id=5, direction=-1)

pytestmark = [
    pytest.mark.vcan,
    pytest.mark.skipif(not Path(f"/sys/class/net/{CHANNEL}").exists(),
                       reason=f"no {CHANNEL} interface (tests/vcan/run_in_vm.sh provides one)"),
]

_POSE_LINE = re.compile(r"true pose x=(?P<x>-?[\d.]+) m y=(?P<y>-?[\d.]+) m theta=(?P<theta>-?[\d.]+) rad;"
                        r" wheels (?P<wl>-?[\d.]+)/(?P<wr>-?[\d.]+) rad/s")


def log_text(log_path: Path) -> str:
    return log_path.read_text(errors="replace")


def sent_bad_frames(log_path: Path) -> dict[str, int] | None:
    """The simulator's report of the bad frames it sent, e.g. {'nan': 5, 'error_frame': 5, ...}."""
    found = re.search(r"sent bad frames \{(.*)\}", log_text(log_path))
    if found is None:
        return None
    return {key: int(value) for key, value in re.findall(r"'(\w+)': (\d+)", found.group(1))}


def run(coro: Coroutine[Any, Any, None]) -> None:
    asyncio.run(asyncio.wait_for(coro, 5.0 * guard_s()))


@contextmanager
def simulator(log_path: Path, *extra: str) -> Iterator[subprocess.Popen[bytes]]:
    """``neurotrack sim`` on vcan0, with the same axes as the driver below."""
    command = [
        sys.executable, "-m", "service.cli", "sim",
        "--can-interface", "socketcan", "--can-channel", CHANNEL,
        "--left-node-id", str(LEFT.node_id), "--right-node-id", str(RIGHT.node_id),
        "--left-direction", str(LEFT.direction), "--right-direction", str(RIGHT.direction),
        "--gear-ratio", str(GEAR_RATIO), "--watchdog-timeout-s", "2.0",
        "--wheel-radius-m", str(WHEEL_RADIUS_M), "--track-width-m", str(TRACK_WIDTH_M),
        "--plant-rate-hz", "200", "--status-interval-s", "0.1", *extra,
    ]
    with log_path.open("wb") as log:
        process = subprocess.Popen(command, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
    try:
        yield process
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(timeout=20.0)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


def driver() -> tuple[OdriveCanLink, OdriveWheels, WheelOdometry]:
    link = OdriveCanLink(interface="socketcan", channel=CHANNEL, bitrate=None, dbc_path=DBC_PATH, left=LEFT,
                         right=RIGHT, gear_ratio=GEAR_RATIO, heartbeat_timeout_s=liveness_s(1.0))
    wheels = OdriveWheels(link, arm_timeout_s=guard_s(20.0))
    odometry = WheelOdometry(link, wheel_radius_m=WHEEL_RADIUS_M, track_width_m=TRACK_WIDTH_M,
                             initial_pose=Pose2D(0.0, 0.0, 0.0))
    return link, wheels, odometry


async def wait_until(predicate: Callable[[], bool], what: str, log_path: Path, timeout_s: float | None = None) -> None:
    deadline = time.monotonic() + (guard_s() if timeout_s is None else timeout_s)
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}; simulator log:\n{log_text(log_path)[-4000:]}")
        await asyncio.sleep(0.02)


async def drive(wheels: OdriveWheels, left_radps: float, right_radps: float, duration_s: float) -> None:
    command = DriveCommand(Twist2D(0.0, 0.0), WheelSpeeds(left_radps, right_radps))
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        wheels.send(command)
        await asyncio.sleep(0.02)


def last_true_pose(log_path: Path) -> tuple[Pose2D, WheelSpeeds] | None:
    matches = list(_POSE_LINE.finditer(log_text(log_path)))
    if not matches:
        return None
    m = matches[-1]
    return (Pose2D(float(m["x"]), float(m["y"]), float(m["theta"])), WheelSpeeds(float(m["wl"]), float(m["wr"])))


def test_arm_drive_odometry_then_heartbeat_fault_when_the_simulator_dies(tmp_path: Path) -> None:
    log_path = tmp_path / "sim.log"

    async def scenario() -> None:
        link, wheels, odometry = driver()
        async with link:
            receiver = asyncio.create_task(link.run())
            try:
                with simulator(log_path) as process:
                    await asyncio.wait_for(wheels.wait_available(), guard_s())
                    await wheels.arm()
                    assert link.axis("left").axis_state == AxisState.CLOSED_LOOP_CONTROL
                    assert link.axis("right").axis_state == AxisState.CLOSED_LOOP_CONTROL
                    # A left turn (NED: negative w) at 0.25 m/s, then stop.
                    await drive(wheels, 2.0, 3.0, 1.5)
                    sample = odometry.latest()
                    assert sample is not None and sample.twist.w_radps < 0.0
                    await drive(wheels, 0.0, 0.0, 0.5)
                    await wait_until(lambda: (p := last_true_pose(log_path)) is not None
                                     and p[1] == WheelSpeeds(0.0, 0.0), "the plant at rest", log_path)
                    await asyncio.sleep(0.5)
                    truth = last_true_pose(log_path)
                    pose = odometry.latest()
                    assert truth is not None and pose is not None
                    assert truth[0].x_m > 0.1
                    assert truth[0].theta_rad < -0.1
                    # The simulator logs 4 decimals; float32 turns and the arc steps add far less.
                    assert pose.pose.x_m == pytest.approx(truth[0].x_m, abs=2e-3)
                    assert pose.pose.y_m == pytest.approx(truth[0].y_m, abs=2e-3)
                    assert pose.pose.theta_rad == pytest.approx(truth[0].theta_rad, abs=2e-3)
                    assert wheels.fault() is None
                    counters = link.counters()
                    assert counters["malformed"] == counters["unknown_id"] == counters["tx_full"] == 0
                    process.kill()
                    process.wait()
                    await wait_until(lambda: wheels.fault() is not None, "heartbeat fault", log_path)
                    fault = wheels.fault()
                    assert fault is not None and "no heartbeat" in fault.cause
                    assert "node 4 (left)" in fault.cause or "node 5 (right)" in fault.cause
                await wheels.disarm()
            finally:
                receiver.cancel()
                await asyncio.gather(receiver, return_exceptions=True)

    run(scenario())


def test_bad_frames_on_socketcan_are_filtered_or_counted(tmp_path: Path) -> None:
    """Kernel filters keep foreign ids out; the rest is counted; error frames still arrive."""
    log_path = tmp_path / "sim.log"

    async def scenario() -> None:
        link, wheels, _odometry = driver()
        async with link:
            receiver = asyncio.create_task(link.run())
            try:
                with simulator(log_path, "--fault", "bad-frames:5@1.0"):
                    await asyncio.wait_for(wheels.wait_available(), guard_s())
                    await wait_until(lambda: link.counters()["nonfinite"] >= 5, "the bad frames", log_path)
                    await wait_until(lambda: sent_bad_frames(log_path) is not None, "the sim's report", log_path)
                    sent = sent_bad_frames(log_path)
                    assert sent is not None and sent["nan"] == 5
                    heartbeats = link.counters()["heartbeats"]
                    await wait_until(lambda: link.counters()["heartbeats"] >= heartbeats + 3, "later heartbeats",
                                     log_path)
                    counters = link.counters()
                    assert counters["malformed"] == 5
                    assert counters["nonfinite"] == 5
                    # The kernel filter keeps out the rogue node and the unused command id on our node.
                    assert counters["unknown_id"] == 0
                    assert counters["error_frames"] == sent["error_frame"]
                    assert counters["dispatch_errors"] == 0
                    assert wheels.fault() is None
            finally:
                receiver.cancel()
                await asyncio.gather(receiver, return_exceptions=True)

    run(scenario())
