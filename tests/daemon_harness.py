"""Runs the whole daemon in-process against the simulated ODrive rover on a
python-can virtual bus (a channel of its own per run), and keeps what it wrote."""

from __future__ import annotations

import asyncio
import itertools
import math
from dataclasses import dataclass, field
from typing import Any

from service.cli import run_daemon
from service.config import CONFIG_DIR, DaemonConfig, parse_model
from service.runtime import RunSummary
from service.tracking.telemetry import TrackerStep
from sim.odrive import parse_fault

_channels = itertools.count()


@dataclass
class Observer:
    """A telemetry sink that keeps everything in memory."""

    steps: list[TrackerStep] = field(default_factory=list)
    records: list[tuple[str, dict[str, Any]]] = field(default_factory=list)

    def write(self, topic: str, message: dict[str, Any], log_time_ns: int | None = None) -> None:
        self.records.append((topic, message))

    def write_step(self, step: TrackerStep) -> None:
        self.steps.append(step)

    @property
    def failed(self) -> object | None:
        return None

    def topic(self, name: str) -> list[dict[str, Any]]:
        return [message for topic, message in self.records if topic == name]


def straight_config(**overrides: Any) -> dict[str, Any]:
    """A short straight path on the realistic embedded rover, no recording."""
    base: dict[str, Any] = {
        "control": {"path": {"kind": "waypoints", "points": [[0.0, 0.0], [3.0, 0.0]], "v0_mps": 0.8}},
        "recorder": {"enabled": False},
        "live": {"enabled": False},  # tests/test_live.py serves it on a port of its own
        "sim": {"enabled": True},
        "failsafe": {"startup_timeout_s": 10.0},
    }
    return merge(base, overrides)


def merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    """Nested dicts merge; a dict with a ``kind`` (a path, a controller) replaces the old one whole."""
    out = dict(base)
    for key, value in extra.items():
        nested = isinstance(value, dict) and isinstance(out.get(key), dict) and "kind" not in value
        out[key] = merge(out[key], value) if nested else value
    return out


def run(data: dict[str, Any], faults: tuple[str, ...] = ()) -> tuple[RunSummary, Observer, DaemonConfig]:
    data = merge(data, {"can": {"channel": f"test-daemon-{next(_channels)}"}})
    config = parse_model(DaemonConfig, data, "test config")
    observer = Observer()
    summary = asyncio.run(run_daemon(config, CONFIG_DIR, "test", "test config",
                                     sim_faults=[parse_fault(f) for f in faults], observer=observer))
    return summary, observer, config


def assert_commands_within_acceleration_limits(observer: Observer, config: DaemonConfig) -> None:
    """Every consecutive pair of commands sent respects the acceleration limits."""
    limits = config.rover.limits
    commands = observer.topic("/wheels/command")
    assert commands, "no commands were recorded"
    previous = {"t_monotonic_s": None, "v_mps": 0.0, "w_radps": 0.0}
    for command in commands:
        if previous["t_monotonic_s"] is not None:
            dt = command["t_monotonic_s"] - previous["t_monotonic_s"]
            slack = 1e-9
            assert abs(command["v_mps"] - previous["v_mps"]) <= limits.max_accel_mps2 * (dt + slack) + 1e-9, command
            assert abs(command["w_radps"] - previous["w_radps"]) <= limits.max_ang_accel_radps2 * (dt + slack) + 1e-9
        else:
            assert abs(command["v_mps"]) <= limits.max_accel_mps2 * 0.05
        previous = command
    assert commands[-1]["v_mps"] == 0.0 and commands[-1]["w_radps"] == 0.0


def final_distance(observer: Observer, goal: tuple[float, float]) -> float:
    last = observer.steps[-1]
    return math.hypot(last.pose.x_m - goal[0], last.pose.y_m - goal[1])
