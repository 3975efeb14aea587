"""Reading runs back: ``neurotrack review LOG.mcap [...]``.

Reviews one run from one or more MCAP files (a rotated set, a directory, a
glob; ordered by time), a file the recorder recovered, or a file a crash left
incomplete (its complete records are read, with a warning). A log that holds
only some channels is reviewed for what it has.

It never lies about what it read:

- every chunk's CRC is checked (:mod:`service.recording.log_reader`); a
  damaged chunk is reported with the file, the byte range, the log-time range
  and the messages it held, and the review exits with :data:`EXIT_DAMAGED`
  when the files' own statistics promise messages it could not read;
- the messages the recorder dropped are printed at the top, with the gaps
  they left in ``/tracker/step``;
- a crashed file and its ``.recovered.mcap`` are one file of one run: the
  complete copy is read, once.

It streams: files in the order of their first record, each chunk by chunk in
the order written, messages decoded one at a time into running metrics
(:class:`service.tracking.metrics.MetricsAccumulator`) and decimated plot
series, so memory stays bounded whatever the log's size, and time is linear
in it. With ``--csv`` every step, feedback and event is written as it is read.

A *segment* is a contiguous stretch of ``/tracker/step`` records: a new one
begins at every ``/state`` transition, where the tracking time ``t_s`` goes
back (tracking restarted), and at a gap in the steps longer than
``max(0.5 s, 10 typical steps)`` that neither dropped messages nor a damaged
chunk explain. Steps missing because the recorder dropped them, or because a
chunk was damaged, leave a *hole*: the segment goes on, and the change of the
command across the hole (unknown) is not counted in the per-step metrics.

Times are printed, and plotted, on one axis: seconds since the run's first
record (``t=+12.345 s``), beside the monotonic clock the daemon stamped.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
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

from service.recording import channels
from service.recording.log_reader import (
    Damage,
    FileInfo,
    LogReadError,
    expand_paths,
    one_per_run_file,
    probe,
    read_messages,
)
from service.recording.plots import Marker, PlotData
from service.tracking.metrics import MetricsAccumulator
from service.tracking.telemetry import TrackerStep

logger = logging.getLogger(__name__)

Metrics = dict[str, float | int | str | None]

#: Exit codes of ``neurotrack review``.
EXIT_OK = 0
EXIT_UNREADABLE = 2
#: Messages the files' statistics promise could not be read (a damaged chunk).
EXIT_DAMAGED = 4

__all__ = ["EXIT_DAMAGED", "EXIT_OK", "EXIT_UNREADABLE", "Review", "ReviewError", "expand_paths", "review"]


class ReviewError(Exception):
    """A log cannot be reviewed: no such file, not an MCAP file, damaged beyond recovery."""


@dataclass(frozen=True, slots=True)
class Event:
    """A ``/state`` transition or a ``/failsafe`` event."""

    log_time_ns: int
    order: int  # position among the log's events (ties in log time keep the recorded order)
    t_monotonic_s: float
    kind: str  # "state" or "failsafe"
    from_state: str
    to_state: str
    reason: str


@dataclass(frozen=True, slots=True)
class Gap:
    """Steps missing from the log between two recorded steps."""

    after_step: int  # index of the step before the gap
    from_ns: int
    to_ns: int
    missing_s: float
    #: "dropped" (the recorder counted drops meanwhile), "damaged" (a damaged chunk held them),
    #: or "" (neither: a new segment begins)
    explained_by: str = ""


@dataclass
class _Piece:
    """A stretch of steps with no boundary and no gap inside (holes allowed)."""

    start: int
    stop: int
    state: str
    begins: str  # "start", "state transition", "tracking restarted", "gap"
    accumulator: MetricsAccumulator = field(default_factory=MetricsAccumulator)
    gap: Gap | None = None
    t_rel_s: float = 0.0  # its first step on the review's time axis


@dataclass(frozen=True, slots=True)
class Segment:
    index: int
    start: int  # index of the first step
    stop: int  # one past the last
    state: str  # the state in force (the last transition's to_state before it), "" if none
    end_reason: str  # "state transition", "tracking restarted", "gap of N s", "end of log"


@dataclass
class RunLog:
    """What the review read (the steps themselves are not kept: see :class:`Review`)."""

    files: list[Path]
    infos: list[FileInfo] = field(default_factory=list)
    incomplete_files: list[Path] = field(default_factory=list)
    #: (skipped, kept): the same file of the same run given twice (a crashed file and its recovery).
    duplicates: list[tuple[Path, Path]] = field(default_factory=list)
    states: list[Event] = field(default_factory=list)
    failsafes: list[Event] = field(default_factory=list)
    #: The latest ``/recorder/stats`` of each run (the highest counts), and every (log time, run id,
    #: dropped so far).
    last_stats: dict[str, dict[str, Any]] = field(default_factory=dict)
    drop_history: list[tuple[int, str, int]] = field(default_factory=list)
    summaries: list[dict[str, Any]] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    topic_counts: Counter[str] = field(default_factory=Counter)
    malformed: Counter[str] = field(default_factory=Counter)
    log_levels: Counter[int] = field(default_factory=Counter)
    errors_logged: list[str] = field(default_factory=list)
    errors_logged_count: int = 0
    planned_path: list[tuple[float, float]] = field(default_factory=list)
    steps: int = 0
    holes: list[Gap] = field(default_factory=list)
    first_log_time_ns: int | None = None

    def dropped_messages(self) -> int | None:
        """Messages the recorder dropped, summed over the runs in the log (the last
        ``/recorder/stats`` of each run); None when the log has no stats."""
        if not self.last_stats:
            return None
        return sum(int(stat.get("messages_dropped", 0)) for stat in self.last_stats.values())

    def damage(self) -> list[Damage]:
        return [d for info in self.infos for d in info.damage]

    def missing(self) -> Counter[str]:
        """Messages the files' statistics promise that were not read, per topic."""
        total: Counter[str] = Counter()
        for info in self.infos:
            total.update(info.missing())
        return total

    def t_rel_s(self, log_time_ns: int) -> float:
        """A log time on the review's axis: seconds since the run's first record."""
        return (log_time_ns - (self.first_log_time_ns or log_time_ns)) / 1e9


@dataclass
class Review:
    run: RunLog
    segments: list[Segment]
    metrics: Metrics | None
    segment_metrics: list[Metrics]
    gaps: list[Gap] = field(default_factory=list)
    plot_data: PlotData | None = None
    plots: list[Path] = field(default_factory=list)
    csv_files: list[Path] = field(default_factory=list)

    @property
    def exit_code(self) -> int:
        return EXIT_DAMAGED if self.run.missing() else EXIT_OK


# --- metrics over pieces -------------------------------------------------------------------

def _add_without_change(accumulator: MetricsAccumulator, step: TrackerStep, *, jerk_only: bool = False) -> None:
    """Add a step whose change from the step before is unknown (steps are missing in between): its
    per-step change is left out of the maxima. The jerk of the step after it is unknown too (it is
    the change of that unknown acceleration): ``jerk_only`` for that one."""
    kept = (accumulator.max_dv, accumulator.max_dw, accumulator.peak_accel, accumulator.peak_ang_accel)
    jerk = accumulator.peak_jerk
    accumulator.add(step)
    accumulator.peak_jerk = jerk
    if not jerk_only:
        accumulator.max_dv, accumulator.max_dw, accumulator.peak_accel, accumulator.peak_ang_accel = kept


def _merged(pieces: Sequence[_Piece]) -> MetricsAccumulator:
    """One accumulator for consecutive pieces (the later ones begin without a known change). It
    knows the fields of :class:`MetricsAccumulator`: a field added there must be joined here."""
    if len(pieces) == 1:
        return pieces[0].accumulator
    merged = MetricsAccumulator()
    for piece in pieces:
        a = piece.accumulator
        if a.first is None:
            continue
        settled_throughout = a.settled_since is not None and a.settled_since <= a.first.t_s
        if a.settled_since is None:
            merged.settled_since = None
        elif not (settled_throughout and merged.count and merged.settled_since is not None):
            merged.settled_since = a.settled_since
        merged.first = merged.first or a.first
        merged.last = a.last
        merged.count += a.count
        merged.max_dv = max(merged.max_dv, a.max_dv)
        merged.max_dw = max(merged.max_dw, a.max_dw)
        merged.peak_accel = max(merged.peak_accel, a.peak_accel)
        merged.peak_ang_accel = max(merged.peak_ang_accel, a.peak_ang_accel)
        merged.peak_jerk = max(merged.peak_jerk, a.peak_jerk)
        merged.sum_sq_cross += a.sum_sq_cross
        merged.path_count += a.path_count
        merged.sum_sq_path += a.sum_sq_path
        merged.max_path = max(merged.max_path, a.max_path)
        if a.corner_overshoot is not None:
            merged.corner_overshoot = max(merged.corner_overshoot or 0.0, a.corner_overshoot)
        merged.max_sign_changes = max(merged.max_sign_changes, a.max_sign_changes)
    return merged


# --- the scan: one pass over the messages ------------------------------------------------------

class _Scan:
    """Consumes the run's messages in the order recorded; holds only running figures and decimated series."""

    def __init__(self, run: RunLog, plot: PlotData, csv_dir: Path | None) -> None:
        self.run = run
        self.plot = plot
        self.pieces: list[_Piece] = []
        self.previous: TrackerStep | None = None
        self.previous_ns = 0
        self.state = ""
        self.pending_boundary = ""
        self.after_hole = False
        self.dts: list[float] = []
        self.gap_s = 0.5
        self._csv: dict[str, Any] = {}
        self._csv_files: list[Any] = []
        self.csv_paths: list[Path] = []
        if csv_dir is not None:
            self._open_csv(csv_dir)

    # CSV, written as the messages are read
    def _open_csv(self, out_dir: Path) -> None:
        out_dir.mkdir(parents=True, exist_ok=True)
        for name, header in (("steps.csv.part", ["piece", *STEP_COLUMNS[1:]]),
                             ("feedback.csv", FEEDBACK_COLUMNS), ("events.csv", EVENT_COLUMNS)):
            stream = (out_dir / name).open("w", newline="")
            self._csv_files.append(stream)
            writer = csv.writer(stream)
            writer.writerow(header)
            self._csv[name.split(".")[0]] = writer
            self.csv_paths.append(out_dir / name)

    def close_csv(self, segment_of_piece: Sequence[int]) -> list[Path]:
        for stream in self._csv_files:
            stream.close()
        if not self.csv_paths:
            return []
        part = self.csv_paths[0]
        final = part.with_name("steps.csv")
        with part.open(newline="") as source, final.open("w", newline="") as target:
            reader, writer = csv.reader(source), csv.writer(target)
            next(reader)
            writer.writerow(STEP_COLUMNS)
            for row in reader:
                writer.writerow([segment_of_piece[int(row[0])], *row[1:]])
        part.unlink()
        return [final, *self.csv_paths[1:]]

    def feed(self, topic: str, encoding: str, log_time_ns: int, data: bytes) -> None:
        run = self.run
        run.topic_counts[topic] += 1
        if topic not in REVIEWED_TOPICS or encoding != channels.MESSAGE_ENCODING:
            return
        try:
            body = json.loads(data)
            if not isinstance(body, dict):
                raise channels.MessageDecodeError(f"{topic}: not a JSON object")
            if run.first_log_time_ns is None and topic in TIMELINE_TOPICS:
                run.first_log_time_ns = log_time_ns
            self._dispatch(topic, log_time_ns, body)
        except (ValueError, KeyError, TypeError) as exc:
            run.malformed[topic] += 1
            if run.malformed[topic] == 1:
                logger.warning("malformed message on %s skipped: %s", topic, exc)

    def _dispatch(self, topic: str, log_time_ns: int, body: dict[str, Any]) -> None:
        run = self.run
        if topic == channels.TOPIC_STEP:
            self._step(channels.step_from_message(body), log_time_ns)
        elif topic == channels.TOPIC_WHEEL_FEEDBACK:
            feedback = channels.feedback_from_message(body)
            self.plot.add_feedback(run.t_rel_s(log_time_ns), feedback)
            if "feedback" in self._csv:
                self._csv["feedback"].writerow([
                    log_time_ns, feedback.measured_monotonic_s, feedback.speeds.left_radps,
                    feedback.speeds.right_radps, "" if feedback.left_pos_rad is None else feedback.left_pos_rad,
                    "" if feedback.right_pos_rad is None else feedback.right_pos_rad])
        elif topic == channels.TOPIC_WHEEL_COMMAND:
            self.plot.commands.add((run.t_rel_s(log_time_ns), float(body["v_mps"]), float(body["w_radps"]),
                                    float(body["left_radps"]), float(body["right_radps"])))
        elif topic in (channels.TOPIC_STATE, channels.TOPIC_FAILSAFE):
            self._event(topic, log_time_ns, body)
        elif topic == channels.TOPIC_RECORDER_STATS:
            run_id = str(body.get("run_id", ""))
            dropped = int(body.get("messages_dropped", 0))
            kept = run.last_stats.get(run_id)
            if kept is None or dropped >= int(kept.get("messages_dropped", 0)):  # the counts only grow
                run.last_stats[run_id] = body
            run.drop_history.append((log_time_ns, run_id, dropped))
        elif topic == channels.TOPIC_SUMMARY:
            run.summaries.append(body)
        elif topic == channels.TOPIC_LOG:
            level = int(body.get("level", 0))
            run.log_levels[level] += 1
            if level >= 4:
                run.errors_logged_count += 1
                if len(run.errors_logged) < 20:
                    run.errors_logged.append(str(body.get("message", "")))
        elif topic == channels.TOPIC_PLANNED_PATH:
            run.planned_path = channels.planned_path_from_message(body)
            self.plot.planned_path = run.planned_path

    def _event(self, topic: str, log_time_ns: int, body: dict[str, Any]) -> None:
        run = self.run
        order = len(run.states) + len(run.failsafes)
        t_rel = run.t_rel_s(log_time_ns)
        if topic == channels.TOPIC_STATE:
            event = Event(log_time_ns, order, float(body["t_monotonic_s"]), "state", str(body["from_state"]),
                          str(body["to_state"]), str(body.get("reason", "")))
            run.states.append(event)
            self.state = event.to_state
            self.pending_boundary = "state transition"
            self.plot.markers.append(Marker(t_rel, "state", f"{event.to_state}: {event.reason}"))
        else:
            event = Event(log_time_ns, order, float(body["t_monotonic_s"]), "failsafe", "", str(body["state"]),
                          str(body["cause"]))
            run.failsafes.append(event)
            self.plot.markers.append(Marker(t_rel, "failsafe", event.reason))
        if "events" in self._csv:
            self._csv["events"].writerow([log_time_ns, f"{t_rel:.6f}", event.t_monotonic_s, event.kind,
                                          event.from_state, event.to_state, event.reason])

    def _step(self, step: TrackerStep, log_time_ns: int) -> None:
        run = self.run
        index = run.steps
        previous = self.previous
        begins = ""
        gap: Gap | None = None
        hole = False
        if previous is None:
            begins = "start"
        elif self.pending_boundary:
            begins = self.pending_boundary
        elif step.t_s < previous.t_s:
            begins = "tracking restarted"
        else:
            jump_s = max(step.t_s - previous.t_s, (log_time_ns - self.previous_ns) / 1e9)
            missing_s = jump_s - step.dt_s if step.dt_s > 0 else 0.0
            if jump_s > self.gap_s:
                begins = "gap"
                gap = Gap(index - 1, self.previous_ns, log_time_ns, jump_s)
            elif step.dt_s > 0 and missing_s > 0.5 * step.dt_s:
                hole = True
                run.holes.append(Gap(index - 1, self.previous_ns, log_time_ns, missing_s))
        self.pending_boundary = ""
        if begins:
            if self.pieces:
                self.pieces[-1].stop = index
            piece = _Piece(index, index + 1, self.state, begins, gap=gap, t_rel_s=run.t_rel_s(log_time_ns))
            self.pieces.append(piece)
            if begins == "gap":
                _add_without_change(piece.accumulator, step)
            else:
                piece.accumulator.add(step)
        else:
            piece = self.pieces[-1]
            if hole:
                _add_without_change(piece.accumulator, step)
            elif self.after_hole:
                _add_without_change(piece.accumulator, step, jerk_only=True)
            else:
                piece.accumulator.add(step)
        self.after_hole = hole or begins == "gap"
        piece.stop = index + 1
        if step.dt_s > 0 and len(self.dts) < 201:
            self.dts.append(step.dt_s)
            self.gap_s = max(0.5, 10.0 * statistics.median(self.dts))
        self.plot.add_step(run.t_rel_s(log_time_ns), step)
        if "steps" in self._csv:
            self._csv["steps"].writerow(_step_row(len(self.pieces) - 1, log_time_ns, step))
        self.previous, self.previous_ns = step, log_time_ns
        run.steps += 1


#: The topics the review decodes; the others (poses, transforms, raw traffic) are only counted.
REVIEWED_TOPICS = frozenset({
    channels.TOPIC_STEP, channels.TOPIC_WHEEL_FEEDBACK, channels.TOPIC_WHEEL_COMMAND, channels.TOPIC_STATE,
    channels.TOPIC_FAILSAFE, channels.TOPIC_RECORDER_STATS, channels.TOPIC_SUMMARY, channels.TOPIC_LOG,
    channels.TOPIC_PLANNED_PATH,
})
#: The first of these sets t = 0 of the review's time axis.
TIMELINE_TOPICS = frozenset({
    channels.TOPIC_STEP, channels.TOPIC_WHEEL_FEEDBACK, channels.TOPIC_WHEEL_COMMAND, channels.TOPIC_STATE,
    channels.TOPIC_FAILSAFE, channels.TOPIC_PLANNED_PATH,
})


def _explain(gap: Gap, run: RunLog) -> str:
    """Why steps are missing across a gap: the recorder dropped messages meanwhile, or a damaged
    chunk held that time; "" when neither."""
    for damage in run.damage():
        if damage.start_ns is not None and damage.end_ns is not None and \
                damage.start_ns <= gap.to_ns and damage.end_ns >= gap.from_ns:
            return "damaged"
    # Stats come at least once a second: the drop count before the gap, against the first after it.
    before: dict[str, int] = {}
    after: dict[str, int] = {}
    for time_ns, run_id, dropped in run.drop_history:
        if time_ns <= gap.from_ns:
            before[run_id] = max(before.get(run_id, 0), dropped)
        elif time_ns <= gap.to_ns + 2_000_000_000:
            after[run_id] = max(after.get(run_id, 0), dropped)
    return "dropped" if any(n > before.get(run_id, 0) for run_id, n in after.items()) else ""


def _segments(scan: _Scan) -> tuple[list[Segment], list[list[_Piece]], list[Gap], list[int]]:
    """Pieces joined into segments: a gap explained by dropped or damaged data is a hole, not a boundary."""
    run = scan.run
    groups: list[list[_Piece]] = []
    gaps: list[Gap] = []
    ends: list[str] = []
    for piece in scan.pieces:
        if piece.gap is not None:
            explained = _explain(piece.gap, run)
            gap = Gap(piece.gap.after_step, piece.gap.from_ns, piece.gap.to_ns, piece.gap.missing_s, explained)
            gaps.append(gap)
            if explained and groups:
                groups[-1].append(piece)
                continue
            if groups:
                ends.append(f"gap of {gap.missing_s:.2f} s")
        elif groups:
            ends.append(piece.begins)
        groups.append([piece])
    if groups:
        ends.append("end of log")
    segments = [Segment(n + 1, group[0].start, group[-1].stop, group[0].state, end)
                for n, (group, end) in enumerate(zip(groups, ends, strict=True))]
    segment_of_piece = [n + 1 for n, group in enumerate(groups) for _ in group]
    return segments, groups, gaps, segment_of_piece


# --- the review ------------------------------------------------------------------------------

def _open_run(paths: Sequence[Path]) -> RunLog:
    try:
        files = expand_paths(paths)
    except LogReadError as exc:
        raise ReviewError(str(exc)) from exc
    if not files:
        raise ReviewError("no log files given")
    try:
        infos = [probe(path) for path in files]
    except LogReadError as exc:
        raise ReviewError(str(exc)) from exc
    ordered, skipped = one_per_run_file(infos)
    run = RunLog(files=[i.path for i in ordered], infos=ordered,
                 incomplete_files=[i.path for i in ordered if not i.complete],
                 duplicates=[(a.path, b.path) for a, b in skipped])
    for skipped_info, kept in skipped:
        logger.warning("%s and %s are the same file of run %s: reading %s only", skipped_info.path, kept.path,
                       kept.run_id, kept.path)
    for info in ordered:
        for name, record in info.metadata.items():
            run.metadata.setdefault(name, record)
    return run


def _wheel_geometry(metadata: dict[str, dict[str, str]]) -> tuple[float | None, float | None]:
    """R and D_w as the run recorded them (``neurotrack.config``), to turn wheel speeds into v and w."""
    config = metadata.get(channels.METADATA_CONFIG, {})
    try:
        return float(config["wheel_radius_m"]), float(config["track_width_m"])
    except (KeyError, ValueError):
        pass
    with contextlib.suppress(yaml.YAMLError, AttributeError, KeyError, TypeError, ValueError):
        rover = yaml.safe_load(config.get("yaml", "")).get("rover", {})
        return float(rover["wheel_radius_m"]), float(rover["track_width_m"])
    return None, None


def review(paths: Sequence[Path], *, out_dir: Path | None = None, write_plots: bool = True,
           write_csv: bool = False) -> Review:
    """Read the run once, streaming; write plots and CSV into ``out_dir`` (default: a
    ``<first file>.review`` directory beside the first file)."""
    run = _open_run(paths)
    target = out_dir if out_dir is not None else run.files[0].with_name(run.files[0].stem + ".review")
    wheel_radius_m, track_width_m = _wheel_geometry(run.metadata)
    plot = PlotData(run.files[0].stem, wheel_radius_m=wheel_radius_m, track_width_m=track_width_m)
    scan = _Scan(run, plot, target if write_csv else None)
    try:
        for info in run.infos:
            if not info.complete:
                logger.warning("%s is incomplete (the writer did not finish it): reviewing its complete "
                               "records", info.path)
            for message in read_messages(info):
                scan.feed(*message)
    except LogReadError as exc:
        raise ReviewError(str(exc)) from exc
    finally:
        segments, groups, gaps, segment_of_piece = _segments(scan)
        csv_files = scan.close_csv(segment_of_piece)
    segment_metrics = [dict(_merged(group).metrics()) for group in groups]
    metrics = dict(_merged(scan.pieces).metrics()) if scan.pieces else None
    for segment, group in zip(segments[1:], groups[1:], strict=True):
        plot.markers.append(Marker(group[0].t_rel_s, "segment", f"segment {segment.index}"))
    result = Review(run=run, segments=segments, metrics=metrics, segment_metrics=segment_metrics, gaps=gaps,
                    plot_data=plot, csv_files=csv_files)
    if write_plots and run.steps:
        from service.recording.plots import write_plots as write_pngs  # matplotlib loads only when asked for

        result.plots = write_pngs(plot, target)
    return result


def load_run(paths: Sequence[Path]) -> RunLog:
    """Read the run (see :func:`review`) without writing anything; returns what was read."""
    return review(paths, write_plots=False).run


# --- CSV -----------------------------------------------------------------------------------

STEP_COLUMNS = [
    "segment", "log_time_ns", "t_s", "dt_s", "x_m", "y_m", "theta_rad", "pose_measured_monotonic_s",
    "x_d_m", "y_d_m", "theta_d_rad", "v_d_mps", "w_d_radps", "e_D_m", "e_L_m", "e_theta_rad",
    "v_s_mps", "beta_rad", "v_c_raw_mps", "w_c_raw_radps", "v_c_mps", "w_c_radps", "limited_by",
    "wheel_left_radps", "wheel_right_radps", "finished", "controller",
]
FEEDBACK_COLUMNS = ["log_time_ns", "measured_monotonic_s", "left_radps", "right_radps", "left_pos_rad",
                    "right_pos_rad"]
EVENT_COLUMNS = ["log_time_ns", "t_rel_s", "t_monotonic_s", "kind", "from_state", "to_state", "reason_or_cause"]


def _step_row(segment: int, log_time_ns: int, s: TrackerStep) -> list[object]:
    return [
        segment, log_time_ns, s.t_s, s.dt_s, s.pose.x_m, s.pose.y_m, s.pose.theta_rad,
        s.pose_measured_monotonic_s, s.desired.x_m, s.desired.y_m, s.desired.theta_rad, s.v_d_mps,
        s.w_d_radps, s.e_D_m, s.e_L_m, s.e_theta_rad, "" if s.v_s_mps is None else s.v_s_mps,
        "" if s.beta_rad is None else s.beta_rad, s.v_c_raw_mps, s.w_c_raw_radps, s.v_c_mps, s.w_c_radps,
        "|".join(s.limited_by), s.wheels.left_radps, s.wheels.right_radps, int(s.finished), s.controller,
    ]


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


def _what_is_missing(result: Review) -> list[str]:
    """The lines at the top of a review: damage, missing data, drops and the gaps they left."""
    run = result.run
    lines: list[str] = []
    for damage in run.damage():
        lines.append(f"DAMAGED: {damage.describe()}")
    missing = run.missing()
    if missing:
        per_topic = ", ".join(f"{topic} {n}" for topic, n in sorted(missing.items()))
        lines.append(f"DATA MISSING: {missing.total()} message(s) that the files' statistics promise could not "
                     f"be read ({per_topic}); the figures below are of what was read")
    dropped = run.dropped_messages()
    if dropped is None:
        lines.append("recorder: no /recorder/stats in the log (dropped count unknown)")
    elif dropped:
        lines.append(f"DROPPED: the recorder dropped {dropped} message(s) during the run (its queue was full or "
                     "the disk failed): the log is not every record")
    else:
        lines.append("recorder: 0 message(s) dropped")
    holes = [*run.holes, *(g for g in result.gaps if g.explained_by)]
    if holes:
        missing_s = sum(g.missing_s for g in holes)
        lines.append(f"holes in /tracker/step: {len(holes)} ({missing_s:.2f} s of steps missing; not new "
                     "segments, and the command's change across them is not counted)")
    return lines


def print_review(result: Review, out: IO[str]) -> None:
    run = result.run
    w = out.write
    w(f"log: {len(run.files)} file(s)\n")
    for info in run.infos:
        note = "  (incomplete: read up to the damage)" if not info.complete else ""
        w(f"  {info.path}{note}\n")
    for skipped, kept in run.duplicates:
        w(f"  {skipped}: the same file of the same run as {kept.name}; read once, from {kept.name}\n")
    for line in _what_is_missing(result):
        w(line + "\n")
    run_info = run.metadata.get(channels.METADATA_RUN, {})
    if run_info:
        w(f"run: {run_info.get('run_id', '?')} started {run_info.get('start_time_utc', '?')} on "
          f"{run_info.get('hostname', '?')} (neurotrack {run_info.get('version', '?')})\n")
    recovery = run.metadata.get(channels.METADATA_RECOVERY)
    if recovery:
        w(f"recovered from {recovery.get('source', '?')}: {recovery.get('truncated_bytes', '?')} bytes cut "
          f"({recovery.get('damage') or 'no damage'})\n")
    if run.first_log_time_ns is not None:
        w(f"time axis (events and plots): t=+0 s at log time {run.first_log_time_ns} ns\n")
    w("configuration:\n")
    for line in _config_lines(run.metadata):
        w(line + "\n")
    w("messages:\n")
    for topic, count in sorted(run.topic_counts.items()):
        bad = f" ({run.malformed[topic]} malformed)" if run.malformed.get(topic) else ""
        w(f"  {topic}: {count}{bad}\n")
    if run.planned_path:
        w(f"planned path: {len(run.planned_path)} points (local_ned)\n")
    if run.errors_logged:
        w(f"errors logged: {run.errors_logged_count} (first: {run.errors_logged[0]})\n")
    for summary in run.summaries:
        if "receive_lag_max_s" in summary:
            w(f"CAN receive lag (kernel timestamp to handling): max {summary['receive_lag_max_s'] * 1000:.0f} ms, "
              f"limit {summary.get('receive_lag_limit_s', float('nan')) * 1000:.0f} ms\n")
    w(f"state transitions: {len(run.states)}\n")
    for event in run.states:
        w(f"  t=+{run.t_rel_s(event.log_time_ns):.3f} s (monotonic {event.t_monotonic_s:.3f})  "
          f"{event.from_state} -> {event.to_state}  {event.reason}\n")
    w(f"failsafe events: {len(run.failsafes)}\n")
    for event in run.failsafes:
        w(f"  t=+{run.t_rel_s(event.log_time_ns):.3f} s (monotonic {event.t_monotonic_s:.3f})  "
          f"cause: {event.reason}  -> {event.to_state}\n")
    unexplained = [g for g in result.gaps if not g.explained_by]
    for gap in unexplained:
        w(f"gap in /tracker/step at t=+{run.t_rel_s(gap.from_ns):.3f} s: {gap.missing_s:.2f} s without steps "
          "(no drops or damage explain it: a new segment)\n")
    if result.metrics is None:
        w("tracking: no /tracker/step in the log\n")
    else:
        w(f"tracking metrics (run, {run.steps} steps):\n")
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
    if result.exit_code == EXIT_DAMAGED:
        w(f"review incomplete: data missing (exit code {EXIT_DAMAGED})\n")


def review_json(result: Review) -> dict[str, Any]:
    run = result.run
    return {
        "files": [str(p) for p in run.files],
        "incomplete_files": [str(p) for p in run.incomplete_files],
        "duplicates": [{"skipped": str(a), "read": str(b)} for a, b in run.duplicates],
        "damage": [{"file": str(d.path), "offset": d.offset, "length_bytes": d.length_bytes, "reason": d.reason,
                    "start_ns": d.start_ns, "end_ns": d.end_ns,
                    "messages_lost": None if d.lost is None else dict(d.lost)} for d in run.damage()],
        "missing_messages": dict(run.missing()),
        "metadata": run.metadata,
        "messages": dict(run.topic_counts),
        "malformed": dict(run.malformed),
        "dropped_messages": run.dropped_messages(),
        "holes": len(run.holes) + sum(1 for g in result.gaps if g.explained_by),
        "gaps": [{"from_ns": g.from_ns, "to_ns": g.to_ns, "missing_s": g.missing_s, "explained_by": g.explained_by}
                 for g in result.gaps],
        "first_log_time_ns": run.first_log_time_ns,
        "planned_path": run.planned_path,
        "state_transitions": [_event_json(e, run) for e in run.states],
        "failsafes": [_event_json(e, run) for e in run.failsafes],
        "metrics": result.metrics,
        "segments": [
            {"index": s.index, "first_step": s.start, "last_step": s.stop - 1, "state": s.state,
             "end_reason": s.end_reason, "metrics": m}
            for s, m in zip(result.segments, result.segment_metrics, strict=True)
        ],
        "recorded_summaries": run.summaries,
        "plots": [str(p) for p in result.plots],
        "csv": [str(p) for p in result.csv_files],
        "exit_code": result.exit_code,
    }


def _event_json(event: Event, run: RunLog) -> dict[str, Any]:
    base = {"log_time_ns": event.log_time_ns, "t_rel_s": run.t_rel_s(event.log_time_ns),
            "t_monotonic_s": event.t_monotonic_s}
    if event.kind == "failsafe":
        return {**base, "cause": event.reason, "state": event.to_state}
    return {**base, "from_state": event.from_state, "to_state": event.to_state, "reason": event.reason}


# --- the CLI verb --------------------------------------------------------------------------

def main_review(argv_paths: list[Path], *, out_dir: Path | None, csv: bool, json_out: bool,
                plots: bool = True, stdout: IO[str] | None = None, stderr: IO[str] | None = None) -> int:
    """Review the logs; print to ``stdout``. Exit code 0; :data:`EXIT_UNREADABLE` when a log cannot
    be read (the message, on ``stderr``, names the file); :data:`EXIT_DAMAGED` when messages the
    files' statistics promise could not be read (the review says which, and where)."""
    out = stdout if stdout is not None else sys.stdout
    err = stderr if stderr is not None else sys.stderr
    try:
        result = review(argv_paths, out_dir=out_dir, write_plots=plots, write_csv=csv)
    except ReviewError as exc:
        err.write(f"neurotrack review: {exc}\n")
        return EXIT_UNREADABLE
    except OSError as exc:
        err.write(f"neurotrack review: {exc.filename or ''}: {exc.strerror}\n")
        return EXIT_UNREADABLE
    if json_out:
        json.dump(review_json(result), out, indent=2, default=str)
        out.write("\n")
    else:
        print_review(result, out)
    if result.exit_code != EXIT_OK:
        err.write(f"neurotrack review: {result.run.missing().total()} message(s) the files promise are missing "
                  "(damaged chunks listed in the review)\n")
    return result.exit_code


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
