"""The real-autopilot tier: ArduPilot Rover SITL (``ardurover``), a fresh working directory per test.

The binary is found by ``NEUROTRACK_SITL`` (the ``ardurover`` file or the folder holding it with its
``.parm`` files), else in ``../shared/peers/ardupilot-rover-sitl`` beside the repository. Where it is
absent every test here is skipped with a message saying how to get one. Each vehicle boots at
``--speedup 20`` until its EKF has a position, then runs at real time (``SIM_SPEEDUP 1``).

Ports: ``serial0`` (5760 + 10·I) is ArduPilot's trusted "USB" channel, ``serial1`` is the daemon's
link (signing is enforced there), ``serial2`` is this harness's own observer link.
"""

from __future__ import annotations

import itertools
import os
import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[2]
HOW_TO_GET = ("ArduPilot Rover SITL not found: set NEUROTRACK_SITL to an `ardurover` SITL binary (ArduPilot: "
              "./waf configure --board sitl && ./waf rover; its Tools/autotest/default_params/rover*.parm beside "
              "it), or place it in ../shared/peers/ardupilot-rover-sitl/")
BOOT_TIMEOUT_S = 60.0
_instances = itertools.count(int(os.environ.get("NEUROTRACK_SITL_FIRST_INSTANCE", "4")))


def sitl_folder() -> Path | None:
    configured = os.environ.get("NEUROTRACK_SITL")
    candidates = [Path(configured)] if configured else [REPO.parent / "shared" / "peers" / "ardupilot-rover-sitl"]
    for candidate in candidates:
        binary = candidate if candidate.is_file() else candidate / "ardurover"
        if binary.is_file() and os.access(binary, os.X_OK):
            return binary.parent
    return None


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    here = Path(__file__).parent
    for item in items:
        if here in Path(str(item.fspath)).parents:
            item.add_marker(pytest.mark.sitl)
            if sitl_folder() is None:
                item.add_marker(pytest.mark.skip(reason=HOW_TO_GET))


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


@dataclass
class Sitl:
    """One running ArduPilot Rover SITL process."""

    folder: Path
    workdir: Path
    model: str
    instance: int
    process: subprocess.Popen[bytes] | None = None
    log_path: Path = field(init=False)

    def __post_init__(self) -> None:
        self.log_path = self.workdir / "ardurover.log"

    def port(self, serial: int) -> int:
        return 5760 + 10 * self.instance + serial

    @property
    def daemon_endpoint(self) -> str:
        """The daemon's link: serial1, where ArduPilot enforces signing once a key is stored."""
        return f"tcp:127.0.0.1:{self.port(1)}"

    def start(self, *, speedup: float = 20.0) -> None:
        defaults = [self.folder / "rover.parm"]
        if self.model == "rover-skid":
            defaults.append(self.folder / "rover-skid.parm")
        args = [str(self.folder / "ardurover"), "-S", "--model", self.model, "--speedup", str(speedup),
                "--defaults", ",".join(str(p) for p in defaults), f"-I{self.instance}",
                "--serial0", "tcp:0", "--serial1", "tcp:1", "--serial2", "tcp:2"]
        log = self.log_path.open("ab")
        # Its own session: it exits when its parent dies, and is stopped by its process group.
        self.process = subprocess.Popen(args, cwd=self.workdir, stdout=log, stderr=subprocess.STDOUT,
                                        start_new_session=True)
        log.close()
        deadline = time.monotonic() + BOOT_TIMEOUT_S
        while _port_free(self.port(2)):
            if self.process.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"ardurover did not open its ports; see {self.log_path}")
            time.sleep(0.05)

    def observer(self) -> Any:
        """A blocking pymavlink connection on serial2 (the harness's own link)."""
        from pymavlink import mavutil

        connection = mavutil.mavlink_connection(f"tcp:127.0.0.1:{self.port(2)}", source_system=250,
                                                source_component=190, autoreconnect=True)
        if connection.wait_heartbeat(timeout=BOOT_TIMEOUT_S) is None:
            raise RuntimeError(f"no heartbeat from ardurover on serial2; see {self.log_path}")
        return connection

    def wait_ready_then_real_time(self) -> None:
        """At speedup, wait for the EKF's absolute horizontal position, then run at real time."""
        from pymavlink import mavutil

        link = self.observer()
        try:
            link.mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                       mavutil.mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 100_000, 0, 0, 0, 0, 0)
            wanted = mavutil.mavlink.EKF_POS_HORIZ_ABS | mavutil.mavlink.EKF_VELOCITY_HORIZ
            deadline = time.monotonic() + BOOT_TIMEOUT_S
            while True:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"ardurover's EKF had no position after {BOOT_TIMEOUT_S} s; see {self.log_path}")
                report = link.recv_match(type="EKF_STATUS_REPORT", blocking=True, timeout=1.0)
                if report is not None and report.flags & wanted == wanted:
                    break
            # A little more simulated time for GPS to settle (about 2 s of wall time at speedup 20).
            time.sleep(2.0)
            for _ in range(20):
                link.mav.param_set_send(1, 1, b"SIM_SPEEDUP", 1.0, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
                value = link.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
                if value is not None and value.param_id == "SIM_SPEEDUP" and abs(value.param_value - 1.0) < 1e-6:
                    return
            raise RuntimeError("ardurover did not take SIM_SPEEDUP 1.0")
        finally:
            link.close()

    def stop(self) -> None:
        if self.process is None:
            return
        if self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGTERM)
            try:
                self.process.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                os.killpg(self.process.pid, signal.SIGKILL)
                self.process.wait(timeout=5.0)
        self.process = None


def _free_instance() -> int:
    for instance in _instances:
        if all(_port_free(5760 + 10 * instance + serial) for serial in range(3)):
            return instance
    raise AssertionError("unreachable")


def start_sitl(workdir: Path, model: str = "rover-skid") -> Sitl:
    folder = sitl_folder()
    if folder is None:
        pytest.skip(HOW_TO_GET)
    sitl = Sitl(folder, workdir, model, _free_instance())
    sitl.start()
    sitl.wait_ready_then_real_time()
    return sitl


@pytest.fixture
def sitl(tmp_path: Path) -> Iterator[Sitl]:
    """A fresh skid-steer ArduPilot Rover (default parameters, no stored key), ready, at real time."""
    vehicle = start_sitl(tmp_path)
    try:
        yield vehicle
    finally:
        vehicle.stop()
