"""The MCAP recorder, with real files read back by the ``mcap`` reader.

Covers: every channel round-trips and validates against its schema; stats;
rotation; a full queue drops and counts without blocking; the log handler;
``async with`` never blocks the loop; an unwritable directory, a full disk and
a file-size limit stop recording with one clear error; a writer killed with
SIGKILL loses at most the flush interval; leftovers are recovered on start.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import json
import logging
import math
import re
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import jsonschema  # type: ignore[import-untyped]
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from service.recording import channels
from service.recording.mcap_recovery import is_complete, recover
from service.recording.recorder import Recorder, RecorderError
from service.tracking.telemetry import TrackerStep
from service.tracking.types import Pose2D, WheelFeedback, WheelSpeeds

REPO = Path(__file__).resolve().parents[1]


def make_step(i: int, *, beta: float | None = 0.01, controller: str = "discrete") -> TrackerStep:
    t = 0.01 * i
    return TrackerStep(
        t_s=t, dt_s=0.01 if i else 0.0, pose=Pose2D(math.cos(t), math.sin(t), t + 1.0),
        pose_measured_monotonic_s=1000.0 + t, desired=Pose2D(math.cos(t) + 0.1, math.sin(t), t + 1.1),
        v_d_mps=1.0, w_d_radps=1.0, e_D_m=0.1 / (1 + t), e_L_m=-0.05 / (1 + t), e_theta_rad=0.1 / (1 + t),
        v_s_mps=0.2, beta_rad=beta, v_c_raw_mps=1.2, w_c_raw_radps=1.1, v_c_mps=1.0, w_c_radps=1.0,
        limited_by=("accel",) if i % 2 else (), wheels=WheelSpeeds(12.5, 7.5), finished=False,
        controller=controller,
    )


def read_all(path: Path) -> tuple[list[tuple[str, dict[str, Any], int]], dict[str, dict[str, str]],
                                  dict[str, tuple[str, bytes]]]:
    """(topic, decoded message, log_time) in log-time order, metadata, topic -> (schema name, data)."""
    assert is_complete(path), f"{path} is not a finished MCAP file"
    with path.open("rb") as stream:
        reader = make_reader(stream)
        messages = []
        schemas: dict[str, tuple[str, bytes]] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            assert channel.message_encoding == "json"
            assert schema is not None and schema.encoding == "jsonschema"
            schemas[channel.topic] = (schema.name, schema.data)
            messages.append((channel.topic, json.loads(message.data), message.log_time))
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return messages, metadata, schemas


def by_topic(messages: list[tuple[str, dict[str, Any], int]], topic: str) -> list[dict[str, Any]]:
    return [m for t, m, _ in messages if t == topic]


# --- round trip ------------------------------------------------------------------------------

@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_every_channel_round_trips_and_validates_against_its_schema(tmp_path: Path, compression: str) -> None:
    config = {"yaml": "controller:\n  kind: discrete\n", "source": "config/demo.yaml"}
    recorder = Recorder(tmp_path, metadata={channels.METADATA_CONFIG: config},
                        compression=compression)  # type: ignore[arg-type]
    steps = [make_step(i, beta=None if i == 3 else 0.01 * i) for i in range(50)]
    log = logging.getLogger("test.recorder.roundtrip")
    log.setLevel(logging.DEBUG)
    with recorder:
        handler = recorder.log_handler()
        log.addHandler(handler)
        try:
            for step in steps:
                recorder.write_step(step)
            recorder.write_feedback(WheelFeedback(WheelSpeeds(1.5, -2.0), 0.25, None, 1000.5))
            recorder.write("/wheels/command", {"t_monotonic_s": 1000.5, "state": "tracking", "v_mps": 1.0,
                                               "w_radps": 0.5, "left_radps": 11.25, "right_radps": 8.75})
            recorder.write_state(1000.0, "idle", "tracking", "start requested")
            recorder.write_failsafe(1000.4, "pose stale for 0.3 s", "stopping")
            planned = [(0.0, 0.0), (2.0, 0.0), (2.0, 3.0)]
            planned_ns = time.time_ns()
            recorder.write("/path/planned", channels.planned_path_message(planned, planned_ns), planned_ns)
            recorder.tap("/can/rx", {"t_monotonic_s": 1000.1, "arbitration_id": 0x29, "dlc": 8,
                                     "data_hex": "0011223344556677", "is_error_frame": False,
                                     "is_remote_frame": False, "node_id": 1, "name": "Get_Encoder_Estimates",
                                     "signals": {"Pos_Estimate": 1.5}})
            recorder.tap("/can/tx", {"t_monotonic_s": 1000.2, "arbitration_id": 0x2D, "dlc": 8,
                                     "data_hex": "00" * 8, "is_error_frame": False, "is_remote_frame": False})
            recorder.tap("/mavlink/rx", {"t_monotonic_s": 1000.3, "msg_type": "HEARTBEAT", "msg_id": 0,
                                         "sysid": 1, "compid": 1, "seq": 7, "fields": {"type": 10}})
            recorder.tap("/mavlink/tx", {"t_monotonic_s": 1000.3, "msg_type": "SET_POSITION_TARGET_LOCAL_NED",
                                         "msg_id": 84, "sysid": 255, "compid": 191, "seq": 1, "fields": {}})
            recorder.write_summary({"controller": "discrete", "final_pos_error_m": 0.01, "settle_time_s": None,
                                    "failsafes": ["pose stale"], "counters": {"can": {"rx": 5}}},
                                   t_monotonic_s=1001.0)
            log.debug("debug line")
            log.info("info line")
            log.warning("warning line")
            log.error("error line")
            log.critical("critical line")
        finally:
            log.removeHandler(handler)

    [path] = recorder.files
    assert re.fullmatch(r"neurotrack-\d{8}T\d{6}Z-000\.mcap", path.name)
    messages, metadata, schemas = read_all(path)

    # every channel of the list is there, with the schema of the list, and every message validates
    assert set(schemas) == set(channels.CHANNELS)
    for topic, (schema_name, data) in schemas.items():
        spec = channels.CHANNELS[topic]
        assert schema_name == spec.schema_name
        assert json.loads(data) == json.loads(json.dumps(spec.schema))
    validators = {topic: jsonschema.Draft202012Validator(json.loads(data)) for topic, (_, data) in schemas.items()}
    for topic, message, _ in messages:
        validators[topic].validate(message)

    # the step records come back as the same TrackerSteps
    assert [channels.step_from_message(m) for m in by_topic(messages, "/tracker/step")] == steps
    poses = by_topic(messages, "/pose")
    assert len(poses) == len(steps) == len(by_topic(messages, "/desired_pose"))
    q = poses[5]["pose"]["orientation"]
    assert poses[5]["frame_id"] == "local_ned"
    assert math.isclose(2.0 * math.atan2(q["z"], q["w"]), steps[5].pose.theta_rad)
    [path_message] = by_topic(messages, "/path/planned")
    assert path_message["frame_id"] == "local_ned"
    assert channels.planned_path_from_message(path_message) == planned
    q = path_message["poses"][1]["orientation"]  # facing the next waypoint: east, +pi/2 from north
    assert math.isclose(2.0 * math.atan2(q["z"], q["w"]), math.pi / 2)
    transforms = by_topic(messages, "/tf")
    assert sum(1 for tf in transforms if tf["child_frame_id"] == "base_link") == len(steps)
    assert any(tf["parent_frame_id"] == "map" and tf["child_frame_id"] == "local_ned" for tf in transforms)
    for topic, message, log_time in messages:
        if "timestamp" in message:  # Foxglove messages carry the log time as {sec, nsec}
            assert message["timestamp"]["sec"] * 10**9 + message["timestamp"]["nsec"] == log_time, topic

    [feedback] = by_topic(messages, "/wheels/feedback")
    assert channels.feedback_from_message(feedback) == WheelFeedback(WheelSpeeds(1.5, -2.0), 0.25, None, 1000.5)
    assert by_topic(messages, "/state") == [{"t_monotonic_s": 1000.0, "from_state": "idle",
                                             "to_state": "tracking", "reason": "start requested"}]
    assert by_topic(messages, "/failsafe")[0]["cause"] == "pose stale for 0.3 s"
    assert by_topic(messages, "/summary")[0]["settle_time_s"] is None

    logs = by_topic(messages, "/log")
    assert [(m["message"], m["level"]) for m in logs] == [
        ("debug line", 1), ("info line", 2), ("warning line", 3), ("error line", 4), ("critical line", 5)]
    assert all(m["name"] == "test.recorder.roundtrip" and m["file"] == __file__ and m["line"] > 0 for m in logs)

    # metadata: the caller's configuration and the run record
    assert metadata[channels.METADATA_CONFIG] == config
    run = metadata[channels.METADATA_RUN]
    assert run["hostname"] and run["version"] and run["start_time_utc"].endswith("Z")
    assert run["file_index"] == "0" and run["compression"] == compression

    # the final stats count every message of the file, itself included
    stats = by_topic(messages, "/recorder/stats")
    assert stats[-1]["messages_written"] == len(messages)
    assert stats[-1]["messages_dropped"] == 0
    assert recorder.stats().messages_written == len(messages)


def test_stats_come_at_least_once_a_second_and_bad_records_are_counted(tmp_path: Path) -> None:
    recorder = Recorder(tmp_path, flush_interval_s=0.2)
    with recorder:
        start = time.monotonic()
        i = 0
        while time.monotonic() - start < 2.5:
            recorder.write_step(make_step(i))
            i += 1
            time.sleep(0.01)
        recorder.write("/no/such/topic", {"t_monotonic_s": 1.0})
        recorder.write("/state", {"t_monotonic_s": math.nan, "from_state": "a", "to_state": "b", "reason": ""})
        recorder.write("/state", {"t_monotonic_s": object()})  # not JSON at all
        recorder.write("/state", channels.state_message(1.0, "a", "b", ""), log_time_ns=-5)
        recorder.write_step(make_step(0), log_time_ns="soon")  # type: ignore[arg-type]
        recorder.write_step("not a step", log_time_ns=5)  # type: ignore[arg-type]
        recorder.write_step(make_step(1), log_time_ns=5)  # still recording after all that
    messages, _, _ = read_all(recorder.files[0])
    stats = by_topic(messages, "/recorder/stats")
    assert len(stats) >= 3  # due every 0.2 s here: about a dozen over 2.5 s
    assert [m["t_monotonic_s"] for m in stats] == sorted(m["t_monotonic_s"] for m in stats)
    assert stats[-1]["messages_rejected"] == 3 + 1 + 4 + 4
    assert recorder.stats().messages_rejected == 12
    assert recorder.failed is None
    assert len(by_topic(messages, "/tracker/step")) == i + 1
    assert not by_topic(messages, "/state")


# --- rotation --------------------------------------------------------------------------------

_ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True) | st.integers(-10**6, 10**6)


@settings(max_examples=300, deadline=None)
@given(x=_ANY_FLOAT, y=_ANY_FLOAT, theta=_ANY_FLOAT, dx=_ANY_FLOAT, time_ns=st.integers(-10**12, 2**63))
def test_a_step_written_as_text_is_the_messages_the_encoder_writes(x: float, y: float, theta: float, dx: float,
                                                                    time_ns: int) -> None:
    step = make_step(3)
    step.pose = Pose2D(x, y, theta)
    step.desired = Pose2D(dx, y, theta)
    try:
        expected = [(topic, json.loads(channels.encode(m))) for topic, m in channels.step_messages(step, time_ns)]
    except ValueError:
        with pytest.raises(ValueError, match="not JSON compliant"):
            channels.encoded_step_messages(step, time_ns)
        return
    got = [(topic, json.loads(data)) for topic, data in channels.encoded_step_messages(step, time_ns)]
    assert got == expected


def test_raw_traffic_is_recorded_a_batch_at_a_time_with_every_frame_in_order(tmp_path: Path) -> None:
    frames = [{"t_monotonic_s": 2000.0 + 0.001 * i, "lag_s": 0.0001, "arbitration_id": 0x29 if i % 2 else 0x09,
               "dlc": 8, "data_hex": f"{i:016x}", "is_error_frame": False, "is_remote_frame": False,
               "node_id": i % 2, "name": "Get_Encoder_Estimates",
               "signals": {"Pos_Estimate": 0.5 * i, "Vel_Estimate": -1.0}} for i in range(300)]
    sent = [{"t_monotonic_s": 2000.0005 + 0.01 * i, "arbitration_id": 0x0D, "dlc": 8, "data_hex": "00" * 8,
             "is_error_frame": False, "is_remote_frame": False, "name": "Set_Input_Vel",
             "signals": {"Input_Vel": 0.1 * i, "Input_Torque_FF": 0.0}} for i in range(30)]
    recorder = Recorder(tmp_path, recover_on_start=False)
    with recorder:
        for i, frame in enumerate(frames):
            recorder.tap("/can/rx", frame)
            if i % 10 == 0:
                recorder.tap("/can/tx", sent[i // 10])
        recorder.write_step(make_step(1))
    messages, _, schemas = read_all(recorder.files[0])
    assert schemas["/can/rx"][0] == "neurotrack.RawTrafficBatch"
    validator = jsonschema.Draft202012Validator(json.loads(schemas["/can/rx"][1]))
    batches = by_topic(messages, "/can/rx")
    for batch in batches:
        validator.validate(batch)
        assert batch["count"] == len(batch["frames"])
        assert batch["t_monotonic_s"] == batch["frames"][0]["t_monotonic_s"]
    # far fewer messages than frames, and every frame back in the order it came, with all its fields
    assert len(batches) < len(frames) // 4
    assert [f for b in batches for f in channels.raw_records(b, "/can/rx")] == frames
    assert [f for b in by_topic(messages, "/can/tx") for f in channels.raw_records(b, "/can/tx")] == sent
    assert recorder.stats().messages_rejected == 0


def test_a_bad_raw_record_is_refused_alone_and_the_rest_of_its_batch_is_written(tmp_path: Path) -> None:
    recorder = Recorder(tmp_path, recover_on_start=False)
    with recorder:
        for i in range(20):
            value = math.nan if i == 7 else float(i)  # NaN is not JSON
            recorder.tap("/mavlink/rx", {"t_monotonic_s": 10.0 + i, "msg_type": "LOCAL_POSITION_NED", "msg_id": 32,
                                         "sysid": 1, "compid": 1, "seq": i, "fields": {"x": value}})
    messages, _, _ = read_all(recorder.files[0])
    records = [f for b in by_topic(messages, "/mavlink/rx") for f in channels.raw_records(b, "/mavlink/rx")]
    assert [r["seq"] for r in records] == [i for i in range(20) if i != 7]
    assert recorder.stats().messages_rejected == 1


def test_raw_records_read_the_old_one_frame_layout_and_name_what_is_wrong() -> None:
    old = {"t_monotonic_s": 5.0, "arbitration_id": 0x29, "dlc": 8, "data_hex": "00" * 8,
           "is_error_frame": False, "is_remote_frame": False}
    assert channels.raw_records(old, "/can/rx") == [old]
    with pytest.raises(channels.MessageDecodeError, match=r"/can/rx: missing field 't_monotonic_s'"):
        channels.raw_records({"arbitration_id": 1}, "/can/rx")
    with pytest.raises(channels.MessageDecodeError, match=r"/can/rx.frames\[1\]: field 't_monotonic_s'"):
        channels.raw_records({"t_monotonic_s": 1.0, "count": 2, "frames": [old, {**old, "t_monotonic_s": "x"}]},
                             "/can/rx")
    with pytest.raises(channels.MessageDecodeError, match="not a list of records"):
        channels.raw_records({"t_monotonic_s": 1.0, "count": 1, "frames": "abc"}, "/can/rx")


def test_rotation_by_size_keeps_every_message_in_complete_files(tmp_path: Path) -> None:
    recorder = Recorder(tmp_path, rotate_max_bytes=40_000, flush_interval_s=0.05,
                        metadata={channels.METADATA_CONFIG: {"source": "x.yaml"}})
    steps = [make_step(i) for i in range(3000)]
    with recorder:
        for step in steps:
            recorder.write_step(step)
            if step.t_s * 100 % 50 == 0:
                time.sleep(0.02)  # let the writer flush and look at the size
    files = recorder.files
    assert len(files) >= 3
    assert [f.name[-8:] for f in files] == [f"{i:03d}.mcap" for i in range(len(files))]
    assert len({f.name[:-8] for f in files}) == 1, "one run stamp for every file of the run"
    recorded: list[TrackerStep] = []
    for index, path in enumerate(files):
        messages, metadata, _ = read_all(path)
        assert metadata[channels.METADATA_CONFIG] == {"source": "x.yaml"}
        assert metadata[channels.METADATA_RUN]["file_index"] == str(index)
        assert by_topic(messages, "/recorder/stats")[-1]["file_index"] == index
        assert any(m["child_frame_id"] == "local_ned" for m in by_topic(messages, "/tf"))
        recorded += [channels.step_from_message(m) for m in by_topic(messages, "/tracker/step")]
    assert recorded == steps
    assert sum(f.stat().st_size for f in files) == recorder.stats().bytes_written


def test_rotation_by_duration(tmp_path: Path) -> None:
    recorder = Recorder(tmp_path, rotate_max_duration_s=0.3, flush_interval_s=0.1)
    with recorder:
        start = time.monotonic()
        i = 0
        while len(recorder.files) < 3 and time.monotonic() - start < 30.0:
            recorder.write_step(make_step(i))
            i += 1
            time.sleep(0.005)
    assert len(recorder.files) >= 3
    total = sum(len(by_topic(read_all(f)[0], "/tracker/step")) for f in recorder.files)
    assert total == i


# --- never blocking --------------------------------------------------------------------------

@pytest.fixture
def gated_writer(monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[threading.Event, threading.Event]]:
    """Holds the writer thread inside its first message encoding until released."""
    entered, release = threading.Event(), threading.Event()
    real_encode = channels.encode

    def encode(message: Any) -> bytes:
        if not release.is_set() and threading.current_thread().name == "mcap-recorder":
            entered.set()
            release.wait(30.0)
        return real_encode(message)

    monkeypatch.setattr(channels, "encode", encode)
    yield entered, release
    release.set()


def test_a_full_queue_drops_and_counts_and_never_blocks(
        tmp_path: Path, gated_writer: tuple[threading.Event, threading.Event],
        caplog: pytest.LogCaptureFixture) -> None:
    entered, release = gated_writer
    recorder = Recorder(tmp_path, queue_max_messages=10)
    with recorder:
        recorder.write("/state", channels.state_message(1.0, "a", "b", "first"))
        assert entered.wait(10.0), "the writer never took the first message"
        with caplog.at_level(logging.WARNING, logger="service.recording.recorder"):
            for i in range(30):  # the writer is held: 10 fit, 20 drop
                recorder.write("/state", channels.state_message(2.0 + i, "a", "b", f"n{i}"))
            for i in range(5):  # a step is four messages, dropped as four
                recorder.write_step(make_step(i))
        assert recorder.stats().messages_dropped == 20 + 5 * 4
        assert recorder.stats().queue_depth == 10
        warnings = [r for r in caplog.records if "queue full" in r.getMessage()]
        assert len(warnings) == 1, "one warning for the overflow, not one per message"
        release.set()
    messages, _, _ = read_all(recorder.files[0])
    states = by_topic(messages, "/state")
    assert [m["reason"] for m in states] == ["first", *(f"n{i}" for i in range(10))]
    assert by_topic(messages, "/recorder/stats")[-1]["messages_dropped"] == 40


def test_writers_on_several_threads_at_once_lose_nothing_and_keep_their_order(tmp_path: Path) -> None:
    # The callers' side takes no lock (a deque append): four threads and this one write at the same time.
    per_writer = 2000
    recorder = Recorder(tmp_path, queue_max_messages=5 * per_writer + 100)

    def write(name: str) -> None:
        for i in range(per_writer):
            recorder.write("/state", channels.state_message(float(i), name, "b", f"{name}-{i}"))

    with recorder:
        threads = [threading.Thread(target=write, args=(f"w{k}",)) for k in range(4)]
        for thread in threads:
            thread.start()
        write("main")
        for thread in threads:
            thread.join()
    assert recorder.stats().messages_dropped == 0
    messages, _, _ = read_all(recorder.files[0])
    states = by_topic(messages, "/state")
    assert len(states) == 5 * per_writer
    for name in ("main", "w0", "w1", "w2", "w3"):
        assert [m["reason"] for m in states if m["from_state"] == name] == [f"{name}-{i}" for i in range(per_writer)]


def test_backpressure_waits_for_the_writer_and_drops_nothing(
        tmp_path: Path, gated_writer: tuple[threading.Event, threading.Event]) -> None:
    """Lock step: with the writer held, a full queue makes the caller wait instead of dropping."""
    entered, release = gated_writer
    recorder = Recorder(tmp_path, queue_max_messages=10, backpressure=True)
    written = threading.Event()

    def produce() -> None:
        for i in range(200):
            recorder.write("/state", channels.state_message(float(i), "a", "b", f"n{i}"))
        written.set()

    with recorder:
        producer = threading.Thread(target=produce)
        producer.start()
        assert entered.wait(10.0), "the writer never took the first message"
        assert not written.wait(0.3), "the producer went on past a full queue"
        assert recorder.stats().messages_dropped == 0
        release.set()
        producer.join(30.0)
        assert written.is_set()
    messages, _, _ = read_all(recorder.files[0])
    assert [m["reason"] for m in by_topic(messages, "/state")] == [f"n{i}" for i in range(200)]
    assert by_topic(messages, "/recorder/stats")[-1]["messages_dropped"] == 0


def test_async_with_and_close_never_block_the_loop(
        tmp_path: Path, gated_writer: tuple[threading.Event, threading.Event]) -> None:
    entered, release = gated_writer

    async def main() -> tuple[int, bool]:
        ticks = 0
        async with Recorder(tmp_path) as recorder:
            recorder.write_step(make_step(0))
            assert await asyncio.to_thread(entered.wait, 10.0)
            closing = asyncio.create_task(recorder.aclose())
            for _ in range(20):  # the writer is held, so close() waits; the loop must not
                await asyncio.sleep(0.005)
                ticks += 1
            done_while_held = closing.done()
            release.set()
            await asyncio.wait_for(closing, 30.0)
        return ticks, done_while_held

    ticks, done_while_held = asyncio.run(main())
    assert ticks == 20
    assert not done_while_held
    [path] = sorted(tmp_path.glob("*.mcap"))
    assert len(by_topic(read_all(path)[0], "/tracker/step")) == 1


def test_close_twice_and_write_after_close_are_harmless(tmp_path: Path) -> None:
    recorder = Recorder(tmp_path)
    recorder.write_step(make_step(0))  # before open: dropped, no error
    recorder.open()
    recorder.write_step(make_step(1))
    recorder.close()
    recorder.close()
    recorder.write_step(make_step(2))
    recorder.tap("/can/rx", {"t_monotonic_s": 0.0})
    assert recorder.stats().messages_dropped == 4 + 4 + 1
    with pytest.raises(RecorderError, match="already opened"):
        recorder.open()
    assert len(by_topic(read_all(recorder.files[0])[0], "/tracker/step")) == 1


def test_invalid_settings_are_refused_with_the_field_named(tmp_path: Path) -> None:
    with pytest.raises(RecorderError, match="compression='gzip'"):
        Recorder(tmp_path, compression="gzip")  # type: ignore[arg-type]
    with pytest.raises(RecorderError, match="flush_interval_s=0"):
        Recorder(tmp_path, flush_interval_s=0)
    with pytest.raises(RecorderError, match=r"metadata\['neurotrack.config'\]\['n'\] is int"):
        Recorder(tmp_path, metadata={"neurotrack.config": {"n": 3}})  # type: ignore[dict-item]
    with pytest.raises(RecorderError, match="run_prefix"):
        Recorder(tmp_path, run_prefix="../x")


# --- unwritable, full ------------------------------------------------------------------------

def test_a_directory_under_a_regular_file_is_refused_at_open(tmp_path: Path) -> None:
    blocker = tmp_path / "not_a_dir"
    blocker.write_text("x")
    recorder = Recorder(blocker / "logs")
    with pytest.raises(RecorderError, match=r"not_a_dir/logs.*ENOTDIR|not_a_dir/logs.*EEXIST"):
        recorder.open()
    recorder.close()  # harmless after a failed open


def test_a_read_only_filesystem_is_refused_at_open(mount_tmpfs: Callable[[str], Path]) -> None:
    read_only = mount_tmpfs("ro,size=1m")
    for directory in (read_only, read_only / "logs"):
        with pytest.raises(RecorderError, match=rf"{re.escape(str(read_only))}.*EROFS"):
            Recorder(directory).open()


def _wait_for(condition: Callable[[], bool], timeout_s: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.01)
    return condition()


def test_a_full_disk_stops_recording_with_one_error_and_the_caller_goes_on(
        mount_tmpfs: Callable[[str], Path], caplog: pytest.LogCaptureFixture) -> None:
    small = mount_tmpfs("size=256k")
    recorder = Recorder(small, flush_interval_s=0.05, compression="none")
    with caplog.at_level(logging.ERROR, logger="service.recording.recorder"):
        recorder.open()
        i = 0
        while recorder.failed is None and i < 200_000:
            recorder.write_step(make_step(i))  # never raises, never blocks
            i += 1
            if i % 100 == 0:
                time.sleep(0.005)
        assert _wait_for(lambda: recorder.failed is not None), "recording never noticed the full disk"
        dropped_before = recorder.stats().messages_dropped
        for j in range(100):  # the caller keeps controlling: writes are no-ops counted as dropped
            recorder.write_step(make_step(i + j))
        recorder.close()
        recorder.close()
    failure = recorder.failed
    assert failure is not None
    assert failure.errno == errno.ENOSPC
    assert str(recorder.files[-1]) in failure.message and "ENOSPC" in failure.message
    assert recorder.stats().messages_dropped >= dropped_before + 400
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR and r.name == "service.recording.recorder"]
    assert len(errors) == 1, [r.getMessage() for r in errors]


_FSIZE_CHILD = textwrap.dedent("""
    import json, logging, resource, signal, sys, time
    from pathlib import Path
    from service.recording.recorder import Recorder
    from service.tracking.telemetry import TrackerStep
    from service.tracking.types import Pose2D, WheelSpeeds

    errors = []
    class Count(logging.Handler):
        def emit(self, record):
            if record.levelno >= logging.ERROR and record.name == "service.recording.recorder":
                errors.append(record.getMessage())
    logging.getLogger().addHandler(Count())
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (150_000, 150_000))
    step = TrackerStep(0.0, 0.01, Pose2D(1, 2, 3), 5.0, Pose2D(1, 2, 3), 1, 0, 0, 0, 0, 0.1, 0.2, 1, 0, 1, 0,
                       (), WheelSpeeds(1, 1), False, "neurodynamic")
    recorder = Recorder(Path(sys.argv[1]), flush_interval_s=0.05, compression="none")
    recorder.open()
    deadline = time.monotonic() + 60
    n = 0
    while recorder.failed is None and time.monotonic() < deadline:
        recorder.write_step(step)
        n += 1
        if n % 100 == 0:
            time.sleep(0.005)
    for _ in range(100):
        recorder.write_step(step)
    recorder.close()
    failure = recorder.failed
    print(json.dumps({"errno": failure.errno if failure else None, "message": str(failure),
                      "errors": errors, "file": str(recorder.files[-1])}))
""")


def test_a_file_size_limit_stops_recording_with_one_error(tmp_path: Path) -> None:
    """The same as a full disk where mounting is not possible: RLIMIT_FSIZE makes writes fail with EFBIG."""
    result = subprocess.run([sys.executable, "-c", _FSIZE_CHILD, str(tmp_path)], capture_output=True,
                            text=True, timeout=120, cwd=REPO, check=False)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["errno"] == errno.EFBIG
    assert report["file"] in report["message"] and "EFBIG" in report["message"]
    assert len(report["errors"]) == 1, report["errors"]


# --- crash safety ----------------------------------------------------------------------------

_KILLED_CHILD = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from service.recording.recorder import Recorder
    from service.tracking.telemetry import TrackerStep
    from service.tracking.types import Pose2D, WheelSpeeds

    recorder = Recorder(Path(sys.argv[1]), flush_interval_s=float(sys.argv[2]), fsync_interval_s=1.0,
                        recover_on_start=False)
    recorder.open()
    next_s = time.monotonic()
    i = 0
    while True:
        step = TrackerStep(0.01 * i, 0.01, Pose2D(i, 0, 0), next_s, Pose2D(i, 0, 0), 1, 0, 0, 0, 0, None, None,
                           1, 0, 1, 0, (), WheelSpeeds(1, 1), False, "backstepping")
        log_time_ns = time.time_ns()
        recorder.write_step(step, log_time_ns=log_time_ns)
        print(i, log_time_ns, flush=True)
        i += 1
        next_s += 0.01
        time.sleep(max(0.0, next_s - time.monotonic()))
""")


def test_a_writer_killed_with_sigkill_loses_at_most_the_flush_interval(tmp_path: Path) -> None:
    flush_interval_s = 0.25
    margin_s = 1.0  # generous: a shared, noisy machine
    child = subprocess.Popen([sys.executable, "-c", _KILLED_CHILD, str(tmp_path), str(flush_interval_s)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    written: list[tuple[int, int]] = []
    try:
        assert child.stdout is not None
        first_ns: int | None = None
        for line in child.stdout:
            index, log_time_ns = map(int, line.split())
            written.append((index, log_time_ns))
            first_ns = first_ns or log_time_ns
            if log_time_ns - first_ns > 3.0e9:
                break
        kill_ns = time.time_ns()
        child.kill()
        remaining, _ = child.communicate(timeout=30)
    finally:
        with contextlib.suppress(ProcessLookupError):
            child.kill()
        child.wait(timeout=30)
    assert child.returncode == -9
    written += [tuple(map(int, line.split())) for line in remaining.splitlines() if line.strip()]  # type: ignore[misc]
    assert len(written) > 100, "the child wrote too few steps to judge"

    [left] = sorted(tmp_path.glob("*.mcap"))
    assert not is_complete(left), "a killed writer cannot have written the footer"
    out = tmp_path / "recovered.mcap"
    report = recover(left, out)
    messages, _, _ = read_all(out)
    recovered = {log_time for topic, _, log_time in messages if topic == "/tracker/step"}
    cutoff_ns = kill_ns - int((flush_interval_s + margin_s) * 1e9)
    must_have = [(i, t) for i, t in written if t < cutoff_ns]
    assert must_have, "nothing old enough to check"
    missing = [i for i, t in must_have if t not in recovered]
    assert not missing, f"steps older than the flush interval lost: {missing[:10]}..."
    assert report.messages == len(messages)
    # what was recovered is a prefix of what was written, in order
    steps = [channels.step_from_message(m) for m in by_topic(messages, "/tracker/step")]
    assert [s.pose.x_m for s in steps] == [float(i) for i in range(len(steps))]


def test_files_left_by_a_crash_are_recovered_on_start(tmp_path: Path) -> None:
    first = Recorder(tmp_path, run_prefix="rover")
    with first:
        for i in range(500):
            first.write_step(make_step(i))
    [complete] = first.files
    data = complete.read_bytes()
    crashed = tmp_path / "rover-20000101T000000Z-000.mcap"
    crashed.write_bytes(data[: len(data) * 2 // 3])  # as a crash leaves it: no summary, no footer
    garbage = tmp_path / "rover-20000101T000001Z-000.mcap"
    garbage.write_bytes(b"this was never an MCAP file")
    other_prefix = tmp_path / "other-20000101T000000Z-000.mcap"
    other_prefix.write_bytes(data[:1000])

    second = Recorder(tmp_path, run_prefix="rover")
    with second:
        second.write_step(make_step(0))
    recovered = tmp_path / "rover-20000101T000000Z-000.recovered.mcap"
    assert second.recovered == [recovered]
    assert is_complete(recovered)
    assert not crashed.exists(), "the original goes once its recovery is complete"
    steps = by_topic(read_all(recovered)[0], "/tracker/step")
    assert 0 < len(steps) <= 500
    assert not garbage.exists() and (tmp_path / (garbage.name + ".unrecoverable")).exists()
    assert other_prefix.exists(), "another prefix's files are not touched"
    assert is_complete(complete) and complete.read_bytes() == data
    assert not list(tmp_path.glob("*.tmp"))


# --- the Foxglove layout ---------------------------------------------------------------------

def test_the_foxglove_layout_refers_only_to_recorded_topics_and_fields() -> None:
    layout = json.loads((REPO / "config" / "foxglove_layout.json").read_text())
    panels = layout["configById"]

    def panel_ids(node: Any) -> set[str]:
        return {node} if isinstance(node, str) else panel_ids(node["first"]) | panel_ids(node["second"])

    assert panel_ids(layout["layout"]) == set(panels)
    assert any(name.startswith("3D!") for name in panels)
    three_d = next(cfg for name, cfg in panels.items() if name.startswith("3D!"))
    assert three_d["followTf"] == channels.FRAME_BASE_LINK
    assert set(three_d["topics"]) <= set(channels.CHANNELS)

    paths: list[str] = []
    for config in panels.values():
        paths += [p["value"] for p in config.get("paths", [])]
        if "xAxisPath" in config:
            paths.append(config["xAxisPath"]["value"])
        if "topicPath" in config:
            paths.append(config["topicPath"])
    assert len(paths) > 15
    for path in paths:
        topic, _, fields = path.partition(".")
        assert topic in channels.CHANNELS, path
        schema: Any = channels.CHANNELS[topic].schema
        for name in filter(None, fields.split(".")):
            assert name in schema.get("properties", {}), f"{path}: no field {name!r}"
            schema = schema["properties"][name]
    plotted = " ".join(paths)
    for needed in ("v_c_raw_mps", "v_c_mps", "w_c_raw_radps", "w_c_radps", "e_D_m", "e_L_m", "e_theta_rad",
                   "v_s_mps", "beta_rad", "/wheels/command.left_radps", "/wheels/feedback.speeds.left_radps",
                   "pose.x_m", "desired.x_m"):
        assert needed in plotted, needed
