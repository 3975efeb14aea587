"""The whole daemon against the real ArduPilot Rover on serial1: a signed run, the stream rate it
really gets, and a lost link named as such."""

from __future__ import annotations

import ast
import asyncio
import logging
import os
import secrets
from pathlib import Path
from typing import Any

import pytest

from drivers.ardupilot.signing_setup import setup_signing
from drivers.mavlink.signing import SigningKey
from service.cli import run_daemon
from service.config import CONFIG_DIR, DaemonConfig, parse_model
from service.runtime import RunSummary
from tests.daemon_harness import Observer, merge
from tests.sitl.conftest import Sitl


def config_for(sitl: Sitl, **overrides: Any) -> DaemonConfig:
    data: dict[str, Any] = {
        "control": {"rate_hz": 20, "goal_tolerance_m": 0.3,
                    "path": {"kind": "waypoints", "points": [[0.0, 0.0], [3.0, 0.0]], "v0_mps": 0.8}},
        "pose_source": {"kind": "mavlink"},
        "actuator": {"kind": "mavlink"},
        "mavlink": {"endpoint": sitl.daemon_endpoint, "set_guided_and_arm": True, "stream_rate_hz": 50.0},
        # With signing on, this Rover was measured silent for up to about a second right after arming.
        "failsafe": {"startup_timeout_s": 40, "pose_stale_s": 1.5},
        "recorder": {"enabled": False},
    }
    return parse_model(DaemonConfig, merge(data, overrides), "sitl test config")


def with_key(tmp_path: Path, key: SigningKey) -> str:
    path = tmp_path / "signing.key"
    path.write_text(key.secret.hex())
    os.chmod(path, 0o600)
    return str(path)


def run(coro: Any) -> Any:
    return asyncio.run(asyncio.wait_for(coro, 120.0))


def test_a_signed_run_on_the_real_autopilot_with_the_rate_it_really_gets(
        sitl: Sitl, tmp_path: Path, caplog: pytest.LogCaptureFixture, capsys: pytest.CaptureFixture[str]) -> None:
    key = SigningKey(secrets.token_bytes(32))

    async def main() -> tuple[RunSummary, Observer]:
        await setup_signing(sitl.daemon_endpoint, key, source_system=1, source_component=191)
        observer = Observer()
        config = config_for(sitl, mavlink={"signing_key_file": with_key(tmp_path, key)})
        summary = await run_daemon(config, CONFIG_DIR, "test", "sitl test config", observer=observer)
        return summary, observer

    with caplog.at_level(logging.INFO):
        summary, observer = run(main())
    assert summary.exit_code == 0, (summary.ended_by, summary.failsafes)
    assert summary.ended_by.startswith("path finished")
    assert len(observer.steps) > 20
    messages = [record.getMessage() for record in caplog.records]
    # 50 Hz is ACCEPTED and 40 Hz arrives (0.8 x SCHED_LOOP_RATE 50): measured, and asked for again.
    assert any("LOCAL_POSITION_NED granted at 50.0 Hz but arrives at" in m for m in messages), messages
    # Every frame of the vehicle was signed with our key (the summary prints the non-zero counters).
    printed = capsys.readouterr().out
    counters_line = next(line for line in printed.splitlines() if "mavlink counters:" in line)
    counters = ast.literal_eval(counters_line.split("mavlink counters:", 1)[1].strip())
    assert counters["rx_messages"] > 100, counters
    assert not {"rx_unsigned", "rx_bad_signature", "rx_replayed", "rx_stale_new_stream"} & counters.keys(), counters


def test_the_real_autopilot_going_away_is_named_as_a_lost_link(sitl: Sitl) -> None:
    async def main() -> RunSummary:
        observer = Observer()

        async def pull_the_plug() -> None:
            while len(observer.steps) < 20:  # noqa: ASYNC110 (tracking for a second)
                await asyncio.sleep(0.05)
            await asyncio.to_thread(sitl.stop)

        plug = asyncio.create_task(pull_the_plug())
        summary = await run_daemon(config_for(sitl), CONFIG_DIR, "test", "sitl test config", observer=observer)
        plug.cancel()
        return summary

    summary = run(main())
    assert summary.exit_code == 1
    assert summary.failsafes and summary.failsafes[0].startswith(
        f"autopilot and ardupilot_guided: MAVLink link lost: {sitl.daemon_endpoint} down for"), summary.failsafes
