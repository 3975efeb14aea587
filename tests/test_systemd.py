"""systemd's notify protocol over a real AF_UNIX datagram socket."""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from service.systemd import SystemdNotifier


def bound_socket(path: Path) -> socket.socket:
    server = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    server.bind(str(path))
    server.settimeout(0.2)
    return server


def receive_all(server: socket.socket, until_s: float) -> list[str]:
    messages: list[str] = []
    while time.monotonic() < until_s:
        try:
            messages.append(server.recv(4096).decode())
        except TimeoutError:
            continue
    return messages


def test_notifier_sends_ready_status_and_rate_limited_watchdog(tmp_path: Path) -> None:
    path = tmp_path / "notify.sock"
    server = bound_socket(path)
    notifier = SystemdNotifier({"NOTIFY_SOCKET": str(path), "WATCHDOG_USEC": "200000"})
    assert notifier.active and notifier.watchdog_interval_s == 0.1
    notifier.ready("waiting")
    for k in range(30):  # 30 feeds over 0.3 s of fake time: one per 0.1 s gets through
        notifier.feed_watchdog(now_s=100.0 + k * 0.01)
    notifier.stopping()
    messages = receive_all(server, time.monotonic() + 0.5)
    assert messages[0] == "READY=1\nSTATUS=waiting"
    assert messages.count("WATCHDOG=1") == 3
    assert messages[-1] == "STOPPING=1"
    notifier.close()


def test_without_systemd_nothing_is_sent_and_nothing_fails() -> None:
    notifier = SystemdNotifier({})
    assert not notifier.active and notifier.watchdog_interval_s is None
    notifier.ready("x")
    notifier.feed_watchdog()


def test_the_daemon_feeds_the_watchdog_while_its_loop_runs(tmp_path: Path) -> None:
    path = tmp_path / "notify.sock"
    server = bound_socket(path)
    env = {**os.environ, "NOTIFY_SOCKET": str(path), "WATCHDOG_USEC": "400000"}
    env.pop("WATCHDOG_PID", None)
    process = subprocess.Popen([sys.executable, "-m", "service.cli", "run", "--no-record"], env=env,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        messages = receive_all(server, time.monotonic() + 6.0)
    finally:
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=60) == 0
    messages += receive_all(server, time.monotonic() + 0.5)
    assert any(m.startswith("READY=1") for m in messages)
    assert any(m.startswith("STATUS=tracking") for m in messages), messages[:10]
    assert messages.count("WATCHDOG=1") >= 5  # every 0.2 s while tracking
    assert messages[-1] == "STOPPING=1"


def test_ready_comes_only_after_the_devices_answered(tmp_path: Path) -> None:
    path = tmp_path / "notify.sock"
    server = bound_socket(path)
    env = {**os.environ, "NOTIFY_SOCKET": str(path)}
    process = subprocess.Popen([sys.executable, "-m", "service.cli", "run", "--no-record"], env=env,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    messages: list[str] = []
    try:
        deadline = time.monotonic() + 60.0
        while not any(m.startswith("READY=1") for m in messages) and time.monotonic() < deadline:
            messages += receive_all(server, time.monotonic() + 0.5)
    finally:
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=60) == 0
    ready = next(i for i, m in enumerate(messages) if m.startswith("READY=1"))
    assert any(m.startswith("STATUS=waiting") for m in messages[:ready]), messages
    # The READY status names what answered: both axes by node id, heard.
    assert "left node 0 heard" in messages[ready] and "right node 1 heard" in messages[ready], messages[ready]


UNIT = Path(__file__).resolve().parent.parent / "config" / "neurotrack.service"
ANALYZE = shutil.which("systemd-analyze")


def _unit_with_a_real_executable(tmp_path: Path) -> Path:
    """The shipped unit, its ExecStart pointed at this checkout's neurotrack (verify checks it exists)."""
    executable = Path(sys.executable).parent / "neurotrack"
    if not executable.exists():
        pytest.skip(f"{executable} missing: make setup installs it")
    unit = tmp_path / "neurotrack.service"
    unit.write_text(re.sub(r"^ExecStart=\S+", f"ExecStart={executable}", UNIT.read_text(), flags=re.MULTILINE))
    return unit


@pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze missing (Debian package systemd)")
def test_the_unit_verifies_silently(tmp_path: Path) -> None:
    assert ANALYZE is not None
    result = subprocess.run([ANALYZE, "verify", str(_unit_with_a_real_executable(tmp_path))],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0 and result.stdout == "" and result.stderr == "", result


@pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze missing (Debian package systemd)")
def test_the_unit_exposure_is_at_most_3_and_it_keeps_what_the_daemon_needs(tmp_path: Path) -> None:
    assert ANALYZE is not None
    result = subprocess.run([ANALYZE, "security", "--offline=yes", str(_unit_with_a_real_executable(tmp_path))],
                            capture_output=True, text=True, timeout=120)
    match = re.search(r"Overall exposure level for neurotrack\.service: (\d+\.\d+)", result.stdout)
    assert match is not None, result.stdout[-2000:] + result.stderr
    assert float(match.group(1)) <= 3.0
    text = UNIT.read_text()
    families = re.search(r"^RestrictAddressFamilies=(.*)$", text, re.MULTILINE)
    assert families is not None and "AF_CAN" in families.group(1).split()
    assert "AF_UNIX" in families.group(1).split()  # sd_notify
    assert re.search(r"^RestartPreventExitStatus=1 2 4$", text, re.MULTILINE)
