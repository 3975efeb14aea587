"""The review tool on real recordings: complete, recovered, incomplete, rotated, partial, not MCAP."""

from __future__ import annotations

import csv
import io
import itertools
import json
import math
from pathlib import Path
from typing import Any

import pytest

from service.recording import channels
from service.recording.mcap_recovery import recover
from service.recording.recorder import Recorder
from service.recording.review import EXIT_DAMAGED, main_review, review
from service.tracking.metrics import tracking_metrics
from service.tracking.telemetry import TrackerStep
from service.tracking.types import Pose2D, WheelFeedback, WheelSpeeds

T0_NS = 1_800_000_000 * 10**9


def make_step(t_s: float, *, offset_m: float = 0.3, controller: str = "neurodynamic") -> TrackerStep:
    decay = math.exp(-2.0 * t_s)
    e_L = offset_m * decay
    return TrackerStep(
        t_s=t_s, dt_s=0.01 if t_s > 0 else 0.0, pose=Pose2D(t_s, e_L, 0.05 * decay),
        pose_measured_monotonic_s=500.0 + t_s, desired=Pose2D(t_s, 0.0, 0.0), v_d_mps=1.0, w_d_radps=0.0,
        e_D_m=0.0, e_L_m=-e_L, e_theta_rad=-0.05 * decay, v_s_mps=0.1 * decay, beta_rad=None,
        v_c_raw_mps=1.0 + 0.2 * decay, w_c_raw_radps=0.5 * decay, v_c_mps=1.0 + 0.1 * decay,
        w_c_radps=0.4 * decay, limited_by=("accel",) if t_s < 0.05 else (), wheels=WheelSpeeds(10.0, 9.0),
        finished=False, controller=controller,
    )


def record(directory: Path, *, steps: list[TrackerStep] | None = None, with_feedback: bool = True,
           **settings: Any) -> Recorder:
    """Record a run: idle -> tracking, the steps (log time = T0 + t_s), a failsafe, tracking -> stopped."""
    steps = [make_step(0.01 * i) for i in range(300)] if steps is None else steps
    recorder = Recorder(directory, metadata={channels.METADATA_CONFIG: {
        "yaml": "name: demo\ncontroller:\n  kind: neurodynamic\n  A: 5.0\n", "source": "config/demo.yaml"}},
        **settings)
    with recorder:
        recorder.write_state(499.9, "idle", "tracking", "start", log_time_ns=T0_NS - 10**6)
        for step in steps:
            recorder.write_step(step, log_time_ns=T0_NS + round(step.t_s * 1e9))
            if with_feedback:
                recorder.write_feedback(WheelFeedback(WheelSpeeds(9.9, 9.1), None, None,
                                                      step.pose_measured_monotonic_s),
                                        log_time_ns=T0_NS + round(step.t_s * 1e9))
        end_ns = T0_NS + round(steps[-1].t_s * 1e9) + 10**6
        recorder.write_failsafe(503.1, "pose stale for 0.35 s", "stopping", log_time_ns=end_ns)
        recorder.write_state(503.1, "tracking", "stopped", "failsafe", log_time_ns=end_ns)
        recorder.write_summary(tracking_metrics(steps), log_time_ns=end_ns)
    return recorder


def run_review(paths: list[Path], tmp_path: Path, **kwargs: Any) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    options = {"out_dir": tmp_path / "review", "csv": False, "json_out": False, **kwargs}
    code = main_review(paths, stdout=out, stderr=err, **options)
    return code, out.getvalue(), err.getvalue()


def review_json(paths: list[Path], tmp_path: Path, **kwargs: Any) -> dict[str, Any]:
    code, out, err = run_review(paths, tmp_path, json_out=True, **kwargs)
    assert code == 0, err
    return json.loads(out)  # type: ignore[no-any-return]


def same_metrics(got: dict[str, Any], expected: dict[str, Any]) -> None:
    assert got.keys() == expected.keys()
    for key, value in expected.items():
        if isinstance(value, float):
            assert got[key] == pytest.approx(value, rel=1e-12, abs=1e-12), key
        else:
            assert got[key] == value, key


def test_review_of_a_complete_run(tmp_path: Path) -> None:
    steps = [make_step(0.01 * i) for i in range(300)]
    recorder = record(tmp_path / "logs", steps=steps)
    code, text, err = run_review(recorder.files, tmp_path, csv=True)
    assert code == 0, err
    assert "controller: neurodynamic" in text
    assert "cause: pose stale for 0.35 s" in text
    assert "0 message(s) dropped" in text
    assert "controller.kind: neurodynamic" in text and "source: config/demo.yaml" in text
    assert "idle -> tracking" in text

    result = review_json(recorder.files, tmp_path, plots=False)
    same_metrics(result["metrics"], dict(tracking_metrics(steps)))
    assert len(result["segments"]) == 1
    # t_rel_s: on the axis of the plots, from the run's first record (the state change 1 ms before T0)
    assert result["failsafes"] == [{"log_time_ns": result["failsafes"][0]["log_time_ns"], "t_monotonic_s": 503.1,
                                    "t_rel_s": pytest.approx(2.992), "cause": "pose stale for 0.35 s",
                                    "state": "stopping"}]
    assert result["dropped_messages"] == 0
    assert result["metadata"]["neurotrack.config"]["source"] == "config/demo.yaml"
    assert result["recorded_summaries"][0]["steps"] == 300

    names = sorted(p.name for p in (tmp_path / "review").glob("*.png"))
    assert names == ["errors.png", "neurons.png", "path.png", "velocities.png", "wheels.png"]
    with (tmp_path / "review" / "steps.csv").open() as stream:
        rows = list(csv.DictReader(stream))
    assert len(rows) == len(steps)
    assert float(rows[42]["e_L_m"]) == steps[42].e_L_m and rows[0]["limited_by"] == "accel"
    assert rows[0]["beta_rad"] == "" and rows[-1]["segment"] == "1"
    with (tmp_path / "review" / "events.csv").open() as stream:
        kinds = [row["kind"] for row in csv.DictReader(stream)]
    assert kinds == ["state", "failsafe", "state"]
    with (tmp_path / "review" / "feedback.csv").open() as stream:
        assert len(list(csv.DictReader(stream))) == len(steps)


def test_segments_split_at_state_transitions_restarts_and_gaps(tmp_path: Path) -> None:
    first = [make_step(0.01 * i) for i in range(100)]
    second = [make_step(0.01 * i, offset_m=0.5) for i in range(150)]  # tracking restarted: t_s from 0
    recorder = Recorder(tmp_path / "logs")
    with recorder:
        for step in first:
            recorder.write_step(step, log_time_ns=T0_NS + round(step.t_s * 1e9))
        recorder.write_state(1.0, "tracking", "holding", "paused", log_time_ns=T0_NS + 2 * 10**9)
        recorder.write_state(2.0, "holding", "tracking", "resumed", log_time_ns=T0_NS + 3 * 10**9)
        for step in second:
            recorder.write_step(step, log_time_ns=T0_NS + 4 * 10**9 + round(step.t_s * 1e9))
        for step in second[:50]:  # a third stretch after a 10 s gap, no transition, t_s going on
            later = TrackerStep(**{**{f: getattr(step, f) for f in step.__dataclass_fields__},
                                   "t_s": step.t_s + 20.0})
            recorder.write_step(later, log_time_ns=T0_NS + 14 * 10**9 + round(later.t_s * 1e9))
    segments = review(recorder.files, write_plots=False).segments
    assert [(s.start, s.stop) for s in segments] == [(0, 100), (100, 250), (250, 300)]
    assert segments[0].end_reason == "state transition"
    assert segments[1].state == "tracking" and segments[1].end_reason.startswith("gap of")
    result = review_json(recorder.files, tmp_path, plots=True)
    same_metrics(result["segments"][1]["metrics"], dict(tracking_metrics(second)))
    same_metrics(result["segments"][0]["metrics"], dict(tracking_metrics(first)))
    # One set of plots for the run, the segments marked on its time axis (not a set per segment).
    assert sorted(p.name for p in (tmp_path / "review").glob("*.png")) == \
        ["errors.png", "neurons.png", "path.png", "velocities.png", "wheels.png"]


def test_review_of_a_recovered_file_and_of_an_incomplete_one(tmp_path: Path) -> None:
    steps = [make_step(0.01 * i) for i in range(3000)]
    recorder = record(tmp_path / "logs", steps=steps, flush_interval_s=0.01, chunk_size_bytes=20_000)
    [path] = recorder.files
    data = path.read_bytes()
    crashed = tmp_path / "crashed.mcap"
    crashed.write_bytes(data[: len(data) // 2])

    incomplete = review_json([crashed], tmp_path, plots=False)
    assert incomplete["incomplete_files"] == [str(crashed)]
    kept = incomplete["metrics"]["steps"]
    assert 0 < kept < len(steps)
    same_metrics(incomplete["metrics"], dict(tracking_metrics(steps[:kept])))

    recovered = tmp_path / "crashed.recovered.mcap"
    recover(crashed, recovered)
    code, text, err = run_review([recovered], tmp_path)
    assert code == 0, err
    assert "recovered from" in text and str(crashed) in text
    result = review_json([recovered], tmp_path, plots=False)
    assert result["incomplete_files"] == [] and result["metrics"]["steps"] == kept


def test_review_of_a_rotated_set_in_any_order_given(tmp_path: Path) -> None:
    steps = [make_step(0.01 * i) for i in range(2000)]
    recorder = record(tmp_path / "logs", steps=steps, rotate_max_bytes=60_000, flush_interval_s=0.01,
                      with_feedback=False)
    files = recorder.files
    assert len(files) >= 3
    expected = dict(tracking_metrics(steps))
    for given in ([tmp_path / "logs"], [Path(str(tmp_path / "logs" / "*.mcap"))], list(reversed(files))):
        result = review_json(given, tmp_path, plots=False)
        assert result["files"] == [str(f) for f in files]
        same_metrics(result["metrics"], expected)
        assert len(result["segments"]) == 1


def test_review_of_a_partial_log(tmp_path: Path) -> None:
    recorder = Recorder(tmp_path / "logs")
    with recorder:
        recorder.write_failsafe(10.0, "actuator fault: axis 1 error 0x40", "stopped")
    code, text, err = run_review(recorder.files, tmp_path)
    assert code == 0, err
    assert "no /tracker/step in the log" in text
    assert "actuator fault: axis 1 error 0x40" in text
    assert "(no configuration recorded)" in text
    assert not (tmp_path / "review").exists() or not list((tmp_path / "review").glob("*.png"))


def test_a_file_that_is_not_mcap_is_an_error_naming_it(tmp_path: Path) -> None:
    bogus = tmp_path / "holiday.mcap"
    bogus.write_text("not a log at all\n")
    code, out, err = run_review([bogus], tmp_path)
    assert code != 0 and out == ""
    assert "holiday.mcap" in err and "not an MCAP file" in err
    code, _, err = run_review([tmp_path / "nope.mcap"], tmp_path)
    assert code != 0 and "nope.mcap: no such file" in err
    (tmp_path / "empty").mkdir()
    code, _, err = run_review([tmp_path / "empty"], tmp_path)
    assert code != 0 and "no .mcap files" in err


def _chunk_offsets(path: Path) -> list[tuple[int, int, int, int]]:
    """(offset, length, start_ns, end_ns) of each chunk, from the file's index."""
    from mcap.reader import make_reader

    with path.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    return [(c.chunk_start_offset, c.chunk_length, c.message_start_time, c.message_end_time)
            for c in summary.chunk_indexes]


def test_a_flipped_byte_in_a_chunk_is_reported_with_where_and_how_much_and_fails(tmp_path: Path) -> None:
    steps = [make_step(0.01 * i) for i in range(3000)]
    recorder = record(tmp_path / "logs", steps=steps, chunk_size_bytes=20_000, flush_interval_s=0.01)
    [path] = recorder.files
    chunks = _chunk_offsets(path)
    assert len(chunks) > 5
    offset, length, start_ns, end_ns = chunks[len(chunks) // 2]
    data = bytearray(path.read_bytes())
    data[offset + length - 100] ^= 0x01  # inside the compressed records, not the chunk's own header
    path.write_bytes(bytes(data))

    code, text, err = run_review([path], tmp_path)
    assert code == EXIT_DAMAGED
    assert f"DAMAGED: {path.name} bytes {offset}..{offset + length}" in text
    assert "DATA MISSING" in text and "missing" in err
    result = json.loads(run_review([path], tmp_path, json_out=True, plots=False)[1])
    [damage] = result["damage"]
    assert (damage["offset"], damage["start_ns"], damage["end_ns"]) == (offset, start_ns, end_ns)
    lost = damage["messages_lost"]
    assert lost["/tracker/step"] > 0
    assert result["missing_messages"] == lost  # all that is missing is the damaged chunk's
    assert result["metrics"]["steps"] == len(steps) - lost["/tracker/step"]
    assert result["exit_code"] == EXIT_DAMAGED
    # The steps the damaged chunk held are a hole explained by the damage, not a new segment.
    assert len(result["segments"]) == 1


def test_a_crashed_file_and_its_recovery_in_one_folder_are_one_run(tmp_path: Path) -> None:
    steps = [make_step(0.01 * i) for i in range(2000)]
    logs = tmp_path / "logs"
    recorder = record(logs, steps=steps, flush_interval_s=0.01, chunk_size_bytes=20_000)
    [path] = recorder.files
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])  # as a crash leaves it
    recovered = logs / path.name.replace(".mcap", ".recovered.mcap")
    recover(path, recovered)

    result = review_json([logs], tmp_path, plots=False)
    assert result["files"] == [str(recovered)]
    assert result["duplicates"] == [{"skipped": str(path), "read": str(recovered)}]
    kept = result["metrics"]["steps"]
    assert 0 < kept < len(steps)
    assert len(result["segments"]) == 1
    assert result["messages"]["/tracker/step"] == kept
    code, text, _ = run_review([logs], tmp_path, plots=False)
    assert code == 0 and f"the same file of the same run as {recovered.name}" in text


def test_a_gap_the_recorder_dropped_is_a_hole_not_a_segment(tmp_path: Path) -> None:
    """Steps missing while the recorder counted drops: one segment, and the drops at the top."""
    before = [make_step(0.01 * i) for i in range(150)]
    after = [make_step(0.01 * i) for i in range(250, 400)]  # 1 s of steps missing, t_s going on
    recorder = Recorder(tmp_path / "logs")
    with recorder:
        run_id = recorder.run_id
        stat = {"t_monotonic_s": 0.0, "run_id": run_id, "file_index": 0, "messages_written": 1,
                "messages_rejected": 0, "bytes_written": 1, "queue_depth": 0}
        recorder.write("/recorder/stats", {**stat, "messages_dropped": 0}, log_time_ns=T0_NS + 10**9)
        for step in [*before, *after]:
            recorder.write_step(step, log_time_ns=T0_NS + round(step.t_s * 1e9))
        # what the recorder's own stats say after such an episode: the drop count went up
        recorder.write("/recorder/stats", {**stat, "messages_dropped": 400}, log_time_ns=T0_NS + 3 * 10**9)
    code, text, _ = run_review(recorder.files, tmp_path, plots=False)
    assert code == 0
    lines = text.splitlines()
    assert any(line.startswith("DROPPED: the recorder dropped 400 message(s)") for line in lines[:6])
    assert any(line.startswith("holes in /tracker/step: 1 (1.01 s") for line in lines[:7]), text
    result = review_json(recorder.files, tmp_path, plots=False)
    assert len(result["segments"]) == 1 and result["gaps"][0]["explained_by"] == "dropped"
    # The command's change across the hole is unknown: the metrics are those of the two stretches.
    peak = max(tracking_metrics(before)["peak_accel_mps2"],  # type: ignore[type-var]
               _peak_without_the_first_change(after))
    assert result["metrics"]["peak_accel_mps2"] == pytest.approx(peak)
    assert result["metrics"]["steps"] == len(before) + len(after)
    accels = [(b.v_c_mps - a.v_c_mps) / b.dt_s for a, b in itertools.pairwise(after)]
    jerk_after = max(abs(y - x) / 0.01 for x, y in itertools.pairwise(accels))
    assert result["metrics"]["peak_jerk_mps3"] == pytest.approx(
        max(tracking_metrics(before)["peak_jerk_mps3"], jerk_after))  # type: ignore[type-var]


def _peak_without_the_first_change(steps: list[TrackerStep]) -> float:
    return max(abs(b.v_c_mps - a.v_c_mps) / b.dt_s for a, b in itertools.pairwise(steps))


def test_review_memory_holds_decimated_series_only() -> None:
    from service.recording.plots import Decimated

    series = Decimated(("t", "x"), max_points=100)
    for i in range(100_000):
        series.add((float(i), float(i)))
    assert len(series) <= 200
    arrays = series.arrays()
    assert arrays["t"][0] == 0.0 and arrays["t"][-1] == 99_999.0  # first and last kept
    assert (arrays["t"][1:-1] % series.stride == 0).all()
