"""Reading runs back: ``neurotrack review LOG.mcap [...]``.

Loads one run from one or more MCAP files (a rotated set, a directory, a glob;
ordered by time), a file the recorder recovered, or a file a crash left
incomplete (its complete records are read, with a warning). A log that holds
only some channels is reviewed for what it has.

Prints the tracking metrics (:func:`service.tracking.metrics.tracking_metrics`) for the
run and for each tracking segment, the failsafe events, the state
transitions, the recorder's dropped-message count and the run's
configuration; writes the plots of :mod:`service.recording.plots`, and with ``--csv``
the time series as CSV.

A *segment* is a contiguous stretch of ``/tracker/step`` records: a new one
begins at every ``/state`` transition, where the tracking time ``t_s`` goes
back (tracking restarted), and at a gap in the steps longer than
``max(0.5 s, 10 median steps)``.
"""

from __future__ import annotations

import argparse
import csv
import glob
import json
import logging
import math
import statistics
import sys
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import yaml
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata

from service.recording import channels
from service.recording.mcap_recovery import RecoveryError, Salvage, is_complete
from service.tracking.metrics import tracking_metrics
from service.tracking.telemetry import TrackerStep
from service.tracking.types import WheelFeedback

logger = logging.getLogger(__name__)

Metrics = dict[str, float | int | str | None]


class ReviewError(Exception):
    """A log cannot be reviewed: no such file, not an MCAP file, damaged beyond recovery."""


@dataclass(frozen=True, slots=True)
class Event:
    """A ``/state`` transition or a ``/failsafe`` event."""

    log_time_ns: int
    order: int  # position among the log's messages (ties in log time keep the recorded order)
    t_monotonic_s: float
    kind: str  # "state" or "failsafe"
    from_state: str
    to_state: str
    reason: str


@dataclass(frozen=True, slots=True)
class Segment:
    index: int
    start: int  # index of the first step in RunLog.steps
    stop: int  # one past the last
    state: str  # the state in force (the last transition's to_state before it), "" if none
    end_reason: str  # "state transition", "tracking restarted", "gap of N s", "end of log"


@dataclass
class RunLog:
    files: list[Path]
    incomplete_files: list[Path] = field(default_factory=list)
    steps: list[TrackerStep] = field(default_factory=list)
    step_log_times_ns: list[int] = field(default_factory=list)
    feedback: list[WheelFeedback] = field(default_factory=list)
    feedback_log_times_ns: list[int] = field(default_factory=list)
    states: list[Event] = field(default_factory=list)
    failsafes: list[Event] = field(default_factory=list)
    stats: list[dict[str, Any]] = field(default_factory=list)
    summaries: list[dict[str, Any]] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    topic_counts: Counter[str] = field(default_factory=Counter)
    malformed: Counter[str] = field(default_factory=Counter)
    log_levels: Counter[int] = field(default_factory=Counter)
    errors_logged: list[str] = field(default_factory=list)

    def dropped_messages(self) -> int | None:
        """Messages the recorder dropped, summed over the runs in the log (the last
        ``/recorder/stats`` of each run); None when the log has no stats."""
        last: dict[str, int] = {}
        for stat in self.stats:
            run = str(stat.get("run_id", ""))
            last[run] = max(last.get(run, 0), int(stat.get("messages_dropped", 0)))
        return sum(last.values()) if last else None


# --- finding and ordering the files --------------------------------------------------------

def expand_paths(paths: Sequence[Path]) -> list[Path]:
    """Files named, the ``*.mcap`` files of a directory, and glob patterns; each once."""
    found: list[Path] = []
    for given in paths:
        text = str(given)
        if given.is_dir():
            matches = sorted(p for p in given.glob("*.mcap") if p.is_file())
            if not matches:
                raise ReviewError(f"{given}: no .mcap files in this directory")
            found.extend(matches)
        elif any(ch in text for ch in "*?["):
            matches = sorted(Path(p) for p in glob.glob(text) if Path(p).is_file())
            if not matches:
                raise ReviewError(f"{given}: no file matches this pattern")
            found.extend(matches)
        elif given.is_file():
            found.append(given)
        else:
            raise ReviewError(f"{given}: no such file")
    unique: list[Path] = []
    seen: set[Path] = set()
    for path in found:
        key = path.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(path)
    return unique


_RawMessage = tuple[str, str, int, bytes]  # topic, message encoding, log time, data


#: The topics the review decodes; the others (poses, transforms, raw traffic) are only counted.
REVIEWED_TOPICS = frozenset({
    channels.TOPIC_STEP, channels.TOPIC_WHEEL_FEEDBACK, channels.TOPIC_STATE, channels.TOPIC_FAILSAFE,
    channels.TOPIC_RECORDER_STATS, channels.TOPIC_SUMMARY, channels.TOPIC_LOG,
})


@dataclass
class _FileContent:
    path: Path
    complete: bool
    messages: list[_RawMessage] = field(default_factory=list)  # of REVIEWED_TOPICS only
    counts: Counter[str] = field(default_factory=Counter)
    first_log_time_ns: int | None = None

    def add(self, topic: str, encoding: str, log_time_ns: int, data: bytes) -> None:
        self.counts[topic] += 1
        if self.first_log_time_ns is None or log_time_ns < self.first_log_time_ns:
            self.first_log_time_ns = log_time_ns
        if topic in REVIEWED_TOPICS:
            self.messages.append((topic, encoding, log_time_ns, data))


def _read_file(path: Path, metadata: dict[str, dict[str, str]]) -> _FileContent:
    """The messages of one file (through the index when the file is complete, record by
    record up to the damage when it is not)."""
    if is_complete(path):
        content = _FileContent(path, complete=True)
        try:
            with path.open("rb") as stream:
                reader = make_reader(stream)
                for _schema, channel, message in reader.iter_messages(log_time_order=True):
                    content.add(channel.topic, channel.message_encoding, message.log_time, message.data)
                for entry in reader.iter_metadata():
                    metadata.setdefault(entry.name, dict(entry.metadata))
            return content
        except (McapError, ValueError, OSError) as exc:
            logger.warning("%s: the summary says complete but reading failed (%s); reading record by "
                           "record", path, exc)
    content = _FileContent(path, complete=False)
    topics: dict[int, tuple[str, str]] = {}
    try:
        for record in Salvage(path):
            if isinstance(record, Channel):
                topics[record.id] = (record.topic, record.message_encoding)
            elif isinstance(record, Message):
                topic, encoding = topics[record.channel_id]
                content.add(topic, encoding, record.log_time, record.data)
            elif isinstance(record, Metadata):
                metadata.setdefault(record.name, dict(record.metadata))
    except RecoveryError as exc:
        raise ReviewError(str(exc)) from exc
    content.messages.sort(key=lambda m: m[2])
    return content


def load_run(paths: Sequence[Path]) -> RunLog:
    """Read every file (see :func:`expand_paths`) into one :class:`RunLog`, files ordered by
    their first message's log time. Raises :class:`ReviewError` naming the file."""
    files = expand_paths(paths)
    if not files:
        raise ReviewError("no log files given")
    contents: list[_FileContent] = []
    run = RunLog(files=[])
    for path in files:
        content = _read_file(path, run.metadata)
        if not content.complete:
            run.incomplete_files.append(path)
            logger.warning("%s is incomplete (the writer did not finish it): reviewing its %d complete "
                           "messages", path, content.counts.total())
        contents.append(content)
    contents.sort(key=lambda c: (c.first_log_time_ns or 0, str(c.path)))
    run.files = [c.path for c in contents]
    for content in contents:
        run.topic_counts.update(content.counts)
        for topic, encoding, log_time_ns, data in content.messages:
            _ingest(run, topic, encoding, log_time_ns, data)
    return run


def _ingest(run: RunLog, topic: str, encoding: str, log_time_ns: int, data: bytes) -> None:
    if encoding != channels.MESSAGE_ENCODING:
        return
    try:
        body = json.loads(data)
        if not isinstance(body, dict):
            raise channels.MessageDecodeError(f"{topic}: not a JSON object")
        if topic == channels.TOPIC_STEP:
            run.steps.append(channels.step_from_message(body))
            run.step_log_times_ns.append(log_time_ns)
        elif topic == channels.TOPIC_WHEEL_FEEDBACK:
            run.feedback.append(channels.feedback_from_message(body))
            run.feedback_log_times_ns.append(log_time_ns)
        elif topic == channels.TOPIC_STATE:
            order = len(run.states) + len(run.failsafes)
            run.states.append(Event(log_time_ns, order, float(body["t_monotonic_s"]), "state",
                                    str(body["from_state"]), str(body["to_state"]), str(body.get("reason", ""))))
        elif topic == channels.TOPIC_FAILSAFE:
            order = len(run.states) + len(run.failsafes)
            run.failsafes.append(Event(log_time_ns, order, float(body["t_monotonic_s"]), "failsafe", "",
                                       str(body["state"]), str(body["cause"])))
        elif topic == channels.TOPIC_RECORDER_STATS:
            run.stats.append(body)
        elif topic == channels.TOPIC_SUMMARY:
            run.summaries.append(body)
        elif topic == channels.TOPIC_LOG:
            level = int(body.get("level", 0))
            run.log_levels[level] += 1
            if level >= 4:
                run.errors_logged.append(str(body.get("message", "")))
    except (ValueError, KeyError, TypeError) as exc:
        run.malformed[topic] += 1
        if run.malformed[topic] == 1:
            logger.warning("malformed message on %s skipped: %s", topic, exc)


# --- segments and metrics ------------------------------------------------------------------

def split_segments(run: RunLog) -> list[Segment]:
    """Split the steps into tracking segments (see the module docstring)."""
    steps, times = run.steps, run.step_log_times_ns
    if not steps:
        return []
    dts = [s.dt_s for s in steps if s.dt_s > 0.0]
    gap_s = max(0.5, 10.0 * statistics.median(dts)) if dts else 0.5
    transitions = sorted(run.states, key=lambda e: e.log_time_ns)
    segments: list[Segment] = []
    start = 0
    k = 0  # transitions[:k] are at or before the current step

    def state_before(time_ns: int) -> str:
        current = ""
        for event in transitions:
            if event.log_time_ns > time_ns:
                break
            current = event.to_state
        return current

    while k < len(transitions) and transitions[k].log_time_ns <= times[0]:
        k += 1
    for i in range(1, len(steps)):
        reason = ""
        crossed = k
        while crossed < len(transitions) and transitions[crossed].log_time_ns <= times[i]:
            crossed += 1
        if crossed > k:
            reason = "state transition"
        elif steps[i].t_s < steps[i - 1].t_s:
            reason = "tracking restarted"
        elif steps[i].t_s - steps[i - 1].t_s > gap_s or (times[i] - times[i - 1]) / 1e9 > gap_s:
            gap = max(steps[i].t_s - steps[i - 1].t_s, (times[i] - times[i - 1]) / 1e9)
            reason = f"gap of {gap:.2f} s"
        k = crossed
        if reason:
            segments.append(Segment(len(segments) + 1, start, i, state_before(times[start]), reason))
            start = i
    segments.append(Segment(len(segments) + 1, start, len(steps), state_before(times[start]), "end of log"))
    return segments


def run_metrics(steps: Sequence[TrackerStep]) -> Metrics | None:
    return dict(tracking_metrics(steps)) if steps else None


@dataclass
class Review:
    run: RunLog
    segments: list[Segment]
    metrics: Metrics | None
    segment_metrics: list[Metrics]
    plots: list[Path] = field(default_factory=list)
    csv_files: list[Path] = field(default_factory=list)


def review(paths: Sequence[Path], *, out_dir: Path | None = None, write_plots: bool = True,
           write_csv: bool = False) -> Review:
    """Load, split, measure; write plots and CSV into ``out_dir`` (default: a
    ``<first file>.review`` directory beside the first file)."""
    run = load_run(paths)
    segments = split_segments(run)
    result = Review(
        run=run,
        segments=segments,
        metrics=run_metrics(run.steps),
        segment_metrics=[dict(tracking_metrics(run.steps[s.start:s.stop])) for s in segments],
    )
    if not (write_plots or write_csv):
        return result
    target = out_dir if out_dir is not None else run.files[0].with_name(run.files[0].stem + ".review")
    if write_plots and run.steps:
        from service.recording.plots import plot_run  # matplotlib loads only when plots are asked for

        title = run.files[0].stem
        if len(segments) == 1:
            result.plots = plot_run(run.steps, target, title=title, feedback=run.feedback)
        else:
            for segment in segments:
                steps = run.steps[segment.start:segment.stop]
                result.plots += plot_run(steps, target, title=f"{title} segment {segment.index}",
                                         feedback=_feedback_for(run, segment),
                                         prefix=f"segment{segment.index:02d}-")
    if write_csv:
        result.csv_files = write_csv_files(run, segments, target)
    return result


def _feedback_for(run: RunLog, segment: Segment) -> list[WheelFeedback]:
    first, last = run.step_log_times_ns[segment.start], run.step_log_times_ns[segment.stop - 1]
    return [fb for fb, t in zip(run.feedback, run.feedback_log_times_ns, strict=True) if first <= t <= last]


# --- CSV -----------------------------------------------------------------------------------

STEP_COLUMNS = [
    "segment", "log_time_ns", "t_s", "dt_s", "x_m", "y_m", "theta_rad", "pose_measured_monotonic_s",
    "x_d_m", "y_d_m", "theta_d_rad", "v_d_mps", "w_d_radps", "e_D_m", "e_L_m", "e_theta_rad",
    "v_s_mps", "beta_rad", "v_c_raw_mps", "w_c_raw_radps", "v_c_mps", "w_c_radps", "limited_by",
    "wheel_left_radps", "wheel_right_radps", "finished", "controller",
]


def _step_row(segment: int, log_time_ns: int, s: TrackerStep) -> list[object]:
    return [
        segment, log_time_ns, s.t_s, s.dt_s, s.pose.x_m, s.pose.y_m, s.pose.theta_rad,
        s.pose_measured_monotonic_s, s.desired.x_m, s.desired.y_m, s.desired.theta_rad, s.v_d_mps,
        s.w_d_radps, s.e_D_m, s.e_L_m, s.e_theta_rad, "" if s.v_s_mps is None else s.v_s_mps,
        "" if s.beta_rad is None else s.beta_rad, s.v_c_raw_mps, s.w_c_raw_radps, s.v_c_mps, s.w_c_radps,
        "|".join(s.limited_by), s.wheels.left_radps, s.wheels.right_radps, int(s.finished), s.controller,
    ]


def write_csv_files(run: RunLog, segments: Sequence[Segment], out_dir: Path) -> list[Path]:
    """``steps.csv``, ``feedback.csv`` and ``events.csv`` (state transitions and failsafes)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    segment_of = [0] * len(run.steps)
    for segment in segments:
        for i in range(segment.start, segment.stop):
            segment_of[i] = segment.index
    path = out_dir / "steps.csv"
    with path.open("w", newline="") as stream:
        out = csv.writer(stream)
        out.writerow(STEP_COLUMNS)
        for i, (step, t_ns) in enumerate(zip(run.steps, run.step_log_times_ns, strict=True)):
            out.writerow(_step_row(segment_of[i], t_ns, step))
    written.append(path)
    path = out_dir / "feedback.csv"
    with path.open("w", newline="") as stream:
        out = csv.writer(stream)
        out.writerow(["log_time_ns", "measured_monotonic_s", "left_radps", "right_radps", "left_pos_rad",
                      "right_pos_rad"])
        for fb, t_ns in zip(run.feedback, run.feedback_log_times_ns, strict=True):
            out.writerow([t_ns, fb.measured_monotonic_s, fb.speeds.left_radps, fb.speeds.right_radps,
                          "" if fb.left_pos_rad is None else fb.left_pos_rad,
                          "" if fb.right_pos_rad is None else fb.right_pos_rad])
    written.append(path)
    path = out_dir / "events.csv"
    with path.open("w", newline="") as stream:
        out = csv.writer(stream)
        out.writerow(["log_time_ns", "t_monotonic_s", "kind", "from_state", "to_state", "reason_or_cause"])
        for event in sorted(run.states + run.failsafes, key=lambda e: (e.log_time_ns, e.order)):
            out.writerow([event.log_time_ns, event.t_monotonic_s, event.kind, event.from_state, event.to_state,
                          event.reason])
    written.append(path)
    return written


# --- printing ------------------------------------------------------------------------------

def _format_value(value: object) -> str:
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.6g}"
    return "-" if value is None else str(value)


def _config_lines(metadata: dict[str, dict[str, str]], limit: int = 30) -> list[str]:
    config = metadata.get(channels.METADATA_CONFIG)
    if not config:
        return ["  (no configuration recorded)"]
    lines: list[str] = []
    for key, value in config.items():
        if key == "yaml":
            try:
                parsed = yaml.safe_load(value)
            except yaml.YAMLError:
                parsed = None
            if isinstance(parsed, dict):
                lines.append("  yaml:")
                lines.extend(_flatten(parsed, "    "))
                continue
        text = value if "\n" not in value and len(value) <= 100 else f"<{len(value.splitlines())} lines>"
        lines.append(f"  {key}: {text}")
    if len(lines) > limit:
        lines = [*lines[:limit], f"  ... ({len(lines) - limit} more lines)"]
    return lines


def _flatten(tree: dict[Any, Any], indent: str, prefix: str = "") -> Iterator[str]:
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            yield from _flatten(value, indent, f"{name}.")
        else:
            yield f"{indent}{name}: {value}"


def print_review(result: Review, out: IO[str]) -> None:
    run = result.run
    w = out.write
    w(f"log: {len(run.files)} file(s)\n")
    for path in run.files:
        w(f"  {path}{'  (incomplete: read up to the damage)' if path in run.incomplete_files else ''}\n")
    info = run.metadata.get(channels.METADATA_RUN, {})
    if info:
        w(f"run: {info.get('run_id', '?')} started {info.get('start_time_utc', '?')} on "
          f"{info.get('hostname', '?')} (neurotrack {info.get('version', '?')})\n")
    recovery = run.metadata.get(channels.METADATA_RECOVERY)
    if recovery:
        w(f"recovered from {recovery.get('source', '?')}: {recovery.get('truncated_bytes', '?')} bytes cut "
          f"({recovery.get('damage') or 'no damage'})\n")
    w("configuration:\n")
    for line in _config_lines(run.metadata):
        w(line + "\n")
    w("messages:\n")
    for topic, count in sorted(run.topic_counts.items()):
        bad = f" ({run.malformed[topic]} malformed)" if run.malformed.get(topic) else ""
        w(f"  {topic}: {count}{bad}\n")
    dropped = run.dropped_messages()
    if dropped is None:
        w("recorder: no /recorder/stats in the log (dropped count unknown)\n")
    else:
        w(f"recorder: {dropped} message(s) dropped\n")
    if run.errors_logged:
        w(f"errors logged: {len(run.errors_logged)} (first: {run.errors_logged[0]})\n")
    for summary in run.summaries:
        if "receive_lag_max_s" in summary:
            w(f"CAN receive lag (kernel timestamp to handling): max {summary['receive_lag_max_s'] * 1000:.0f} ms, "
              f"limit {summary.get('receive_lag_limit_s', float('nan')) * 1000:.0f} ms\n")
    w(f"state transitions: {len(run.states)}\n")
    for event in run.states:
        w(f"  t={event.t_monotonic_s:.3f} s  {event.from_state} -> {event.to_state}  {event.reason}\n")
    w(f"failsafe events: {len(run.failsafes)}\n")
    for event in run.failsafes:
        w(f"  t={event.t_monotonic_s:.3f} s  cause: {event.reason}  -> {event.to_state}\n")
    if result.metrics is None:
        w("tracking: no /tracker/step in the log\n")
    else:
        w(f"tracking metrics (run, {len(run.steps)} steps):\n")
        for key, value in result.metrics.items():
            w(f"  {key}: {_format_value(value)}\n")
        if len(result.segments) > 1:
            for segment, metrics in zip(result.segments, result.segment_metrics, strict=True):
                state = f", state {segment.state}" if segment.state else ""
                w(f"segment {segment.index} (steps {segment.start}..{segment.stop - 1}{state}; "
                  f"ends: {segment.end_reason}):\n")
                for key, value in metrics.items():
                    w(f"  {key}: {_format_value(value)}\n")
    for summary in run.summaries:
        w("recorded summary:\n")
        for key, value in summary.items():
            w(f"  {key}: {_format_value(value)}\n")
    if result.plots:
        w(f"plots: {len(result.plots)} in {result.plots[0].parent}\n")
    for path in result.csv_files:
        w(f"csv: {path}\n")


def review_json(result: Review) -> dict[str, Any]:
    run = result.run
    return {
        "files": [str(p) for p in run.files],
        "incomplete_files": [str(p) for p in run.incomplete_files],
        "metadata": run.metadata,
        "messages": dict(run.topic_counts),
        "malformed": dict(run.malformed),
        "dropped_messages": run.dropped_messages(),
        "state_transitions": [_event_json(e) for e in run.states],
        "failsafes": [_event_json(e) for e in run.failsafes],
        "metrics": result.metrics,
        "segments": [
            {"index": s.index, "first_step": s.start, "last_step": s.stop - 1, "state": s.state,
             "end_reason": s.end_reason, "metrics": m}
            for s, m in zip(result.segments, result.segment_metrics, strict=True)
        ],
        "recorded_summaries": run.summaries,
        "plots": [str(p) for p in result.plots],
        "csv": [str(p) for p in result.csv_files],
    }


def _event_json(event: Event) -> dict[str, Any]:
    if event.kind == "failsafe":
        return {"log_time_ns": event.log_time_ns, "t_monotonic_s": event.t_monotonic_s, "cause": event.reason,
                "state": event.to_state}
    return {"log_time_ns": event.log_time_ns, "t_monotonic_s": event.t_monotonic_s,
            "from_state": event.from_state, "to_state": event.to_state, "reason": event.reason}


# --- the CLI verb --------------------------------------------------------------------------

def main_review(argv_paths: list[Path], *, out_dir: Path | None, csv: bool, json_out: bool,
                plots: bool = True, stdout: IO[str] | None = None, stderr: IO[str] | None = None) -> int:
    """Review the logs; print to ``stdout``. Exit code 0, or 2 when a log cannot be read
    (the message, on ``stderr``, names the file)."""
    out = stdout if stdout is not None else sys.stdout
    err = stderr if stderr is not None else sys.stderr
    try:
        result = review(argv_paths, out_dir=out_dir, write_plots=plots, write_csv=csv)
    except ReviewError as exc:
        err.write(f"neurotrack review: {exc}\n")
        return 2
    except OSError as exc:
        err.write(f"neurotrack review: {exc.filename or ''}: {exc.strerror}\n")
        return 2
    if json_out:
        json.dump(review_json(result), out, indent=2, default=str)
        out.write("\n")
    else:
        print_review(result, out)
    return 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("logs", nargs="+", type=Path,
                        help="MCAP files, directories of them, or glob patterns (one run, ordered by time)")
    parser.add_argument("--out-dir", type=Path, default=None,
                        help="where plots and CSV go (default: <first log>.review/ beside it)")
    parser.add_argument("--csv", action="store_true", help="also write the time series as CSV")
    parser.add_argument("--json", dest="json_out", action="store_true",
                        help="print the review as JSON instead of text")
    parser.add_argument("--no-plots", dest="plots", action="store_false", help="do not write PNG plots")


def run(args: argparse.Namespace) -> int:
    return main_review(list(args.logs), out_dir=args.out_dir, csv=args.csv, json_out=args.json_out,
                       plots=args.plots)
