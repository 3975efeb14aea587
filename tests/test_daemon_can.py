"""The daemon on CAN, in-process on python-can's virtual bus against the simulated ODrive rover."""

from __future__ import annotations

import gc
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from service.config import ConfigError
from tests.daemon_harness import (
    assert_commands_within_acceleration_limits,
    final_distance,
    merge,
    run,
    straight_config,
)


def test_tracks_a_straight_path_to_the_end_and_stops() -> None:
    summary, observer, config = run(straight_config())
    assert summary.exit_code == 0, summary
    assert summary.ended_by.startswith("path finished")
    assert summary.failsafes == []
    assert [s[1] for s in summary.states] == ["waiting", "arming", "tracking", "stopping", "idle"]
    assert final_distance(observer, (3.0, 0.0)) < config.control.goal_tolerance_m
    assert_commands_within_acceleration_limits(observer, config)
    # Start-up's objects were put out of the cyclic collector's sight when tracking began.
    assert gc.get_freeze_count() > 0


def test_tracks_the_paper_discrete_path_with_its_corners() -> None:
    summary, observer, config = run(straight_config(
        control={"path": {"kind": "waypoints", "file": "paths/paper-discrete.yaml", "v0_mps": 1.0}},
        pose_source={"initial_pose": {"x_m": 5.0, "y_m": 5.0}}, sim={"initial_pose": {"x_m": 5.0, "y_m": 5.0}}))
    assert summary.exit_code == 0, summary
    assert final_distance(observer, (10.0, 15.0)) < config.control.goal_tolerance_m
    assert_commands_within_acceleration_limits(observer, config)
    # Smooth across the corners: the peak acceleration is the limit's, not a jump.
    assert summary.metrics is not None
    assert summary.metrics["peak_accel_mps2"] <= config.rover.limits.max_accel_mps2 + 1e-6


def test_axis_fault_stops_smoothly_and_names_the_node() -> None:
    summary, observer, config = run(straight_config(), faults=("axis-left@2.0",))
    assert summary.exit_code == 1
    assert any("node 0" in cause for cause in summary.failsafes), summary.failsafes
    assert observer.topic("/failsafe")
    assert [s[1] for s in summary.states][-2:] == ["stopping", "idle"]
    assert_commands_within_acceleration_limits(observer, config)


def test_silent_node_makes_the_pose_stale() -> None:
    summary, observer, config = run(straight_config(), faults=("silent-right@2.0",))
    assert summary.exit_code == 1
    assert any("pose stale" in cause for cause in summary.failsafes), summary.failsafes
    assert_commands_within_acceleration_limits(observer, config)


def test_missing_heartbeat_is_a_failsafe_of_its_own() -> None:
    # With a lenient pose-staleness limit, the heartbeat timeout is what fires.
    summary, _, _ = run(straight_config(failsafe={"pose_stale_s": 5.0}), faults=("silent-left@2.0",))
    assert summary.exit_code == 1
    assert any("heartbeat" in cause for cause in summary.failsafes), summary.failsafes


def test_stalled_wheel_is_caught_as_not_following() -> None:
    summary, observer, config = run(straight_config(), faults=("stall-right@2.5",))
    assert summary.exit_code == 1
    assert any("right wheel not following" in cause for cause in summary.failsafes), summary.failsafes
    assert_commands_within_acceleration_limits(observer, config)


def test_bad_frames_are_counted_and_the_run_goes_on() -> None:
    summary, observer, config = run(straight_config(), faults=("bad-frames:200@1.5",))
    assert summary.exit_code == 0, summary.failsafes
    assert summary.ended_by.startswith("path finished")
    assert final_distance(observer, (3.0, 0.0)) < config.control.goal_tolerance_m
    # The loop kept its rate: almost no deadline was missed.
    assert summary.overruns <= summary.cycles // 20


def test_sigterm_stops_the_wheels_idles_the_axes_and_exits_zero() -> None:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    process = subprocess.Popen([sys.executable, "-m", "service.cli", "run", "--no-record"],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    assert process.stdout is not None
    deadline = time.monotonic() + 60.0
    lines: list[str] = []
    for line in process.stdout:  # wait until it is tracking
        lines.append(line)
        if "-> tracking" in line or time.monotonic() > deadline:
            break
    time.sleep(1.0)
    process.send_signal(signal.SIGTERM)
    out, _ = process.communicate(timeout=60)
    text = "".join(lines) + out
    assert process.returncode == 0, text
    assert "tracking -> stopping: SIGTERM" in text
    assert "disarmed" in text  # the axes were set idle
    assert "stopping -> idle" in text


@pytest.mark.parametrize("bad", ["control: {rate_hz: -5}", "rover: {limits: {max_accel_mps2: .inf}}", "nonsense: 1"])
def test_a_broken_config_is_refused_naming_the_field(tmp_path: Path, bad: str) -> None:
    path = tmp_path / "rover.yaml"
    path.write_text(bad + "\n")
    result = subprocess.run([sys.executable, "-m", "service.cli", "run", "--config", str(path)],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert "rover.yaml" in result.stderr
    field = bad.split(":")[0]
    assert field in result.stderr


def test_a_recorded_field_run_reads_back_and_reviews(tmp_path: Path) -> None:
    """The daemon's own log: every channel validates against its schema, a failsafe
    is in it, the CAN traffic is kept raw, and the review agrees with the run."""
    import json

    import jsonschema
    from mcap.reader import make_reader

    from service.recording.review import review

    summary, observer, _ = run(straight_config(recorder={"enabled": True, "directory": str(tmp_path)}),
                               faults=("axis-right@2.5",))
    assert summary.exit_code == 1
    files = sorted(tmp_path.glob("*.mcap"))
    assert len(files) == 1
    topics: dict[str, int] = {}
    with files[0].open("rb") as stream:
        reader = make_reader(stream)
        assert "neurotrack.config" in {record.name for record in reader.iter_metadata()}
        for schema, channel, message in reader.iter_messages():
            assert schema is not None
            jsonschema.validate(json.loads(message.data), json.loads(schema.data))
            topics[channel.topic] = topics.get(channel.topic, 0) + 1
    for topic in ("/tracker/step", "/pose", "/tf", "/wheels/command", "/wheels/feedback", "/state", "/failsafe",
                  "/log", "/can/rx", "/can/tx", "/summary", "/recorder/stats"):
        assert topics.get(topic, 0) > 0, (topic, topics)
    assert topics["/tracker/step"] == len(observer.steps)
    result = review(files, write_plots=False)
    run_log = result.run
    assert [event.reason for event in run_log.failsafes] == summary.failsafes
    assert run_log.steps == len(observer.steps) and result.exit_code == 0
    assert run_log.dropped_messages() == 0
    assert run_log.planned_path == [(0.0, 0.0), (3.0, 0.0)]
    # the stopping phase is in the log: commands sent after tracking ended
    assert topics["/wheels/command"] > len(observer.steps)


def test_a_full_disk_stops_the_recording_not_the_rover(mount_tmpfs: Callable[[str], Path]) -> None:
    disk = mount_tmpfs("size=96k")
    summary, _, _ = run(straight_config(recorder={"enabled": True, "directory": str(disk)}))
    assert summary.exit_code == 0, summary.failsafes
    assert summary.ended_by.startswith("path finished")


def test_a_full_disk_stops_the_rover_when_configured_so(mount_tmpfs: Callable[[str], Path]) -> None:
    disk = mount_tmpfs("size=96k")
    summary, observer, config = run(straight_config(
        recorder={"enabled": True, "directory": str(disk), "stop_on_error": True}))
    assert summary.exit_code == 1
    assert any(cause.startswith("recorder failed") and "ENOSPC" in cause for cause in summary.failsafes), summary
    assert_commands_within_acceleration_limits(observer, config)


def test_an_unwritable_log_directory_is_refused_at_start_when_recording_must_work(
        mount_tmpfs: Callable[[str], Path]) -> None:
    read_only = mount_tmpfs("ro,size=64k")
    with pytest.raises(ConfigError, match="recorder"):
        run(straight_config(recorder={"enabled": True, "directory": str(read_only / "logs"), "stop_on_error": True}))
    # Without stop_on_error the rover runs, unrecorded.
    summary, _, _ = run(straight_config(recorder={"enabled": True, "directory": str(read_only / "logs")}))
    assert summary.exit_code == 0


def test_a_rover_left_beside_its_goal_ends_the_run_with_the_distance_named() -> None:
    # The paper's profile on a 90-degree corner 1 m before the stop: the rover cuts it, and at
    # the stop no forward speed is left to close the lateral error. (With gains that turn harder,
    # such as the tuned defaults, this rover makes the corner: the soft ones keep the case.)
    summary, observer, config = run(straight_config(control={
        "path": {"kind": "waypoints", "points": [[0.0, 0.0], [2.0, 0.0], [2.0, 1.0]], "v0_mps": 0.6,
                 "profile": "paper"},
        "controller": {"kind": "discrete", "A": 5.0, "B": 3.0, "D": 3.0, "k2": 2.0, "k3": 6.0},
        "finish_timeout_s": 3.0}))
    assert summary.exit_code == 1
    assert any("m from the goal after 3 s" in cause for cause in summary.failsafes), summary.failsafes
    assert_commands_within_acceleration_limits(observer, config)


def test_the_planned_profile_brings_the_rover_to_rest_at_a_goal_just_after_a_corner() -> None:
    # The same path with the default profile: it slows for the corner and keeps to it, so the
    # rover reaches the goal and the run ends with it at rest there.
    summary, observer, config = run(straight_config(control={
        "path": {"kind": "waypoints", "points": [[0.0, 0.0], [2.0, 0.0], [2.0, 1.0]], "v0_mps": 0.6},
        "finish_timeout_s": 3.0}))
    assert summary.exit_code == 0, summary.failsafes
    assert "at rest" in summary.ended_by
    assert summary.metrics is not None
    rest = summary.metrics["rest_distance_m"]
    assert isinstance(rest, float) and rest < config.control.goal_tolerance_m
    assert_commands_within_acceleration_limits(observer, config)


def test_a_missing_can_interface_is_a_clear_start_up_error(tmp_path: Path) -> None:
    path = tmp_path / "rover.yaml"
    path.write_text("can: {interface: socketcan, channel: nosuchcan9}\nrecorder: {enabled: false}\n")
    result = subprocess.run([sys.executable, "-m", "service.cli", "run", "--config", str(path)],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 3
    assert "cannot start: cannot open CAN interface 'socketcan' channel 'nosuchcan9'" in result.stderr
    assert "Traceback" not in result.stderr


CAR_ROVER = {"min_turn_radius_m": 0.9, "limits": {"max_speed_mps": 1.0, "max_turn_rate_radps": 1.5,
                                                  "max_wheel_speed_mps": 1.2, "max_accel_mps2": 0.8,
                                                  "max_ang_accel_radps2": 2.0}}
FACING_AWAY = {"x_m": 0.0, "y_m": 0.0, "theta_rad": 2.6}  # 149 degrees off the path's heading


def test_a_car_facing_away_from_its_path_stops_named_as_no_progress() -> None:
    """A car that cannot turn on the spot, started facing 149 degrees away from its path, stalls: its
    desired point waits for it, and every term of (27)-(28) goes to zero with v_r. The run ends
    as a failsafe that says so, and where it stands, not as a rover left 'tracking' forever."""
    summary, observer, config = run(merge(straight_config(), {
        "rover": CAR_ROVER, "pose_source": {"initial_pose": FACING_AWAY}, "sim": {"initial_pose": FACING_AWAY},
        "failsafe": {"no_progress_s": 3.0}}))
    assert summary.exit_code == 1, summary
    cause = summary.ended_by
    assert cause.startswith("no progress: the rover moved 0.0"), cause
    assert "with the path unfinished" in cause and "rover.min_turn_radius_m 0.9 m cannot turn on the spot" in cause
    assert_commands_within_acceleration_limits(observer, config)


def test_the_same_start_on_a_skid_steer_rover_pivots_and_finishes() -> None:
    """The watch is no progress, not a large error: a rover that turns on the spot makes it."""
    summary, _, _ = run(merge(straight_config(), {
        "pose_source": {"initial_pose": FACING_AWAY}, "sim": {"initial_pose": FACING_AWAY},
        "failsafe": {"no_progress_s": 3.0}}))
    assert summary.exit_code == 0 and summary.ended_by.startswith("path finished"), summary
