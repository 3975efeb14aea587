"""The MCAP recorder: every signal of a run, written off the control loop, safe against crashes.

The caller's side (the event loop, the scenario runner, driver callbacks,
logging from any thread) only puts records on a bounded queue: ``write*`` and
``tap`` never block and never raise; when the queue is full the record is
dropped and counted. The recorder is a facade over three collaborators:

- :mod:`service.recording.writer_thread`: the queue, the thread that batches
  records into the ``mcap`` writer, flush/fsync (what a SIGKILL or a power cut
  loses), rotation, and how a write error stops the recording;
- :mod:`service.recording.run_files`: the files' names, opening one (locked,
  with its metadata and transform), finishing it;
- :mod:`service.recording.leftovers`: recovery, at start, of files a crash left
  incomplete, into ``<name>.recovered.mcap``.

Failure. Any ``OSError`` while writing (ENOSPC, EROFS, EIO...) stops the
recording with one logged error that names the path and the errno;
:attr:`Recorder.failed` tells the cause, and later records are counted as
dropped. The caller decides whether to keep controlling. Only :meth:`open`
raises (:class:`RecorderError`), for a directory that cannot be written.
"""

from __future__ import annotations

import asyncio
import logging
import re
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Final, Literal, Self

from service.recording import channels
from service.recording.leftovers import RECOVERY_CLOSE_WAIT_S, LeftoverRecovery
from service.recording.run_files import COMPRESSION, Compression, RunFiles, errno_text, fsync_directory
from service.recording.writer_thread import (
    KIND_MESSAGE,
    KIND_STEP,
    STATS_INTERVAL_S,
    RecorderFailure,
    WriterThread,
)
from service.tracking.telemetry import TrackerStep
from service.tracking.types import WheelFeedback

logger = logging.getLogger(__name__)

__all__ = [
    "RECOVERY_CLOSE_WAIT_S", "STATS_INTERVAL_S", "Compression", "Recorder", "RecorderError", "RecorderFailure",
    "RecorderStats",
]

_PREFIX_RE: Final = re.compile(r"^[A-Za-z0-9_.-]+$")


class RecorderError(Exception):
    """The recorder cannot start: the directory cannot be created or written (EACCES,
    EROFS, ENOSPC, a path under a regular file), or a constructor argument is invalid."""


@dataclass(frozen=True, slots=True)
class RecorderStats:
    messages_written: int
    messages_dropped: int
    messages_rejected: int
    bytes_written: int
    file_index: int
    queue_depth: int


class Recorder:
    """Writes a run's records to MCAP files in ``directory``.

    Files are named ``<run_prefix>-<UTC start>-<index>.mcap`` (:mod:`service.recording.run_files`);
    ``neurotrack-20261212T182233Z-000.mcap``); a new file starts (index + 1)
    when the current one reaches ``rotate_max_bytes`` (checked between batches,
    so a file may pass it by about one chunk) or is ``rotate_max_duration_s``
    old. Every file is complete in itself: schemas, channels, the metadata
    records (``neurotrack.config`` as given in ``metadata``, ``neurotrack.run``
    added here) and the fixed ``map -> local_ned`` transform.

    ``queue_max_messages`` is how many write calls may wait for the writer
    thread (a step, which writes four messages, takes one place). At 100 Hz
    with wheel feedback and raw traffic a daemon makes some 700 calls a second.

    ``backpressure``: a full queue makes ``write*`` wait for room instead of dropping. For a
    lock-step simulation only, where no real time is at stake: never on a control loop.

    Use as ``with recorder:`` or ``async with recorder:``; :meth:`close`
    finishes the file (summary, indexes) and is safe to call twice.
    """

    def __init__(
        self,
        directory: Path,
        *,
        run_prefix: str = "neurotrack",
        rotate_max_bytes: int | None = None,
        rotate_max_duration_s: float | None = None,
        flush_interval_s: float = 1.0,
        fsync_interval_s: float = 1.0,
        queue_max_messages: int = 16384,
        metadata: Mapping[str, Mapping[str, str]] | None = None,
        compression: Compression = "zstd",
        chunk_size_bytes: int = 1024 * 1024,
        recover_on_start: bool = True,
        backpressure: bool = False,
    ) -> None:
        problems: list[str] = []
        if not _PREFIX_RE.match(run_prefix):
            problems.append(f"run_prefix={run_prefix!r} (letters, digits, '_', '.', '-' only)")
        if rotate_max_bytes is not None and rotate_max_bytes <= 0:
            problems.append(f"rotate_max_bytes={rotate_max_bytes!r} (must be > 0 or None)")
        if rotate_max_duration_s is not None and not rotate_max_duration_s > 0:
            problems.append(f"rotate_max_duration_s={rotate_max_duration_s!r} (must be > 0 or None)")
        if not flush_interval_s > 0:
            problems.append(f"flush_interval_s={flush_interval_s!r} (must be > 0)")
        if not fsync_interval_s > 0:
            problems.append(f"fsync_interval_s={fsync_interval_s!r} (must be > 0)")
        if queue_max_messages < 1:
            problems.append(f"queue_max_messages={queue_max_messages!r} (must be >= 1)")
        if compression not in COMPRESSION:
            problems.append(f"compression={compression!r} (one of {', '.join(COMPRESSION)})")
        if chunk_size_bytes < 1:
            problems.append(f"chunk_size_bytes={chunk_size_bytes!r} (must be >= 1)")
        checked_metadata: dict[str, dict[str, str]] = {}
        for name, record in (metadata or {}).items():
            if name == channels.METADATA_RUN:
                problems.append(f"metadata[{name!r}] (the recorder writes that record itself)")
                continue
            for key, value in record.items():
                if not isinstance(key, str) or not isinstance(value, str):
                    problems.append(f"metadata[{name!r}][{key!r}] is {type(value).__name__}, not str")
            checked_metadata[name] = dict(record)
        if problems:
            raise RecorderError("invalid recorder settings: " + "; ".join(problems))

        self.directory = Path(directory)
        self.run_prefix = run_prefix
        self.rotate_max_bytes = rotate_max_bytes
        self.rotate_max_duration_s = rotate_max_duration_s
        self.flush_interval_s = flush_interval_s
        self.fsync_interval_s = fsync_interval_s
        self.compression: Compression = compression
        if rotate_max_bytes is not None:
            chunk_size_bytes = max(1, min(chunk_size_bytes, rotate_max_bytes // 4))
        self._recover_on_start = recover_on_start
        self._run_files = RunFiles(self.directory, run_prefix, compression, chunk_size_bytes, checked_metadata,
                                   flush_interval_s)
        self._writer = WriterThread(self._run_files, queue_max_messages=queue_max_messages,
                                    flush_interval_s=flush_interval_s, fsync_interval_s=fsync_interval_s,
                                    rotate_max_bytes=rotate_max_bytes, rotate_max_duration_s=rotate_max_duration_s,
                                    backpressure=backpressure)
        self._leftovers = LeftoverRecovery(self.directory, run_prefix, lambda: self._run_files.paths)
        self._lock = threading.Lock()
        self._state: Literal["new", "open", "closing", "closed"] = "new"

    # --- lifecycle ----------------------------------------------------------------------------

    def open(self) -> None:
        """Create the directory and the first file, start the writer thread (and the
        recovery of files a crash left behind). Raises :class:`RecorderError`."""
        with self._lock:
            if self._state != "new":
                raise RecorderError(f"recorder for {self.directory} was already opened or closed")
            self._state = "open"
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            self._state = "closed"
            raise RecorderError(f"cannot create the recording directory {self.directory}: "
                                f"{errno_text(exc)}") from exc
        self._run_files.begin()
        try:
            first = self._run_files.open(0)
            fsync_directory(self.directory)
        except OSError as exc:
            self._state = "closed"
            raise RecorderError(f"cannot write a recording in {self.directory}: "
                                f"{errno_text(exc)}") from exc
        self._writer.start(first)
        if self._recover_on_start:
            self._leftovers.start()
        logger.info("recording to %s", first.path)

    def close(self) -> None:
        """Write what is queued, finish the file (summary, indexes), fsync, stop the threads.
        Safe to call twice, and after a failure. Blocks until done: from asyncio use
        :meth:`aclose` (``async with`` does)."""
        with self._lock:
            if self._state in ("new", "closed"):
                self._state = "closed"
                return
            wait_only = self._state == "closing"
            self._state = "closing"
        if not wait_only:
            self._writer.stop()
        self._writer.join()
        # Let a recovery in progress finish, unless it would hold the shutdown up for long:
        # an interrupted recovery leaves the original in place and is tried again next start.
        self._leftovers.close(RECOVERY_CLOSE_WAIT_S)
        with self._lock:
            self._state = "closed"

    async def aclose(self) -> None:
        """:meth:`close` on a worker thread, so the event loop keeps running meanwhile."""
        await asyncio.to_thread(self.close)

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    async def __aenter__(self) -> Self:
        await asyncio.to_thread(self.open)
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                        tb: TracebackType | None) -> None:
        await self.aclose()

    # --- what the callers see -----------------------------------------------------------------

    @property
    def failed(self) -> RecorderFailure | None:
        """Why recording stopped, or None while it works."""
        return self._writer.failure

    @property
    def files(self) -> list[Path]:
        """This run's files, in order (the last one may still be open)."""
        return list(self._run_files.paths)

    @property
    def run_id(self) -> str:
        return self._run_files.run_id

    def stats(self) -> RecorderStats:
        return RecorderStats(
            messages_written=self._writer.written,
            messages_dropped=self._writer.dropped,
            messages_rejected=self._writer.rejected,
            bytes_written=self._writer.bytes,
            file_index=self._writer.file_index,
            queue_depth=len(self._writer.queue),
        )

    def write(self, topic: str, message: dict[str, Any], log_time_ns: int | None = None) -> None:
        """Queue one message on ``topic`` (one of :data:`service.recording.channels.CHANNELS`).

        Never blocks (unless made with ``backpressure``), never raises. The recorder takes
        the dict over: the caller must not change it afterwards. ``log_time_ns`` defaults to the wall clock now.
        """
        self._writer.put((KIND_MESSAGE, topic, message, time.time_ns() if log_time_ns is None else log_time_ns, 1))

    def tap(self, topic: str, message: dict[str, Any]) -> None:
        """A :data:`drivers.interfaces.RawTap`: raw driver traffic on its own channel."""
        self._writer.put((KIND_MESSAGE, topic, message, time.time_ns(), 1))

    def write_step(self, step: TrackerStep, log_time_ns: int | None = None) -> None:
        """Queue a control step: ``/tracker/step``, ``/pose``, ``/desired_pose`` and ``/tf``.

        A lock-step simulation may pass ``log_time_ns`` (e.g. its start plus ``t_s``),
        so that the log plays back at the simulated pace."""
        self._writer.put((KIND_STEP, channels.TOPIC_STEP, step,
                   time.time_ns() if log_time_ns is None else log_time_ns, 4))

    def write_feedback(self, feedback: WheelFeedback, log_time_ns: int | None = None) -> None:
        self.write(channels.TOPIC_WHEEL_FEEDBACK, channels.feedback_message(feedback), log_time_ns)

    def write_state(self, t_monotonic_s: float, from_state: str, to_state: str, reason: str,
                    log_time_ns: int | None = None) -> None:
        self.write(channels.TOPIC_STATE, channels.state_message(t_monotonic_s, from_state, to_state, reason),
                   log_time_ns)

    def write_failsafe(self, t_monotonic_s: float, cause: str, state: str,
                       log_time_ns: int | None = None) -> None:
        self.write(channels.TOPIC_FAILSAFE, channels.failsafe_message(t_monotonic_s, cause, state), log_time_ns)

    def write_summary(self, metrics: Mapping[str, Any], t_monotonic_s: float | None = None,
                      log_time_ns: int | None = None) -> None:
        """The end-of-run summary on ``/summary``: the metrics dict, and whatever the caller adds."""
        self.write(channels.TOPIC_SUMMARY, channels.summary_message(metrics, t_monotonic_s), log_time_ns)

    def log_handler(self, level: int = logging.DEBUG) -> logging.Handler:
        """A :class:`logging.Handler` that records log lines on ``/log`` as ``foxglove.Log``.
        Install it on the root logger; it never blocks (a full queue drops the line)."""
        return _LogHandler(self, level)

    @property
    def recovered(self) -> list[Path]:
        """Files a crash left that this recorder recovered at start (``*.recovered.mcap``)."""
        return self._leftovers.recovered

    @property
    def accepting(self) -> bool:
        """Records are taken (open, not closing, not failed)."""
        return self._writer.accepting


class _LogHandler(logging.Handler):
    """Log records to ``/log`` (``foxglove.Log``). Lines logged before :meth:`Recorder.open`, after
    :meth:`Recorder.close` or after a failure are not recorded (and not counted as dropped)."""

    def __init__(self, recorder: Recorder, level: int) -> None:
        super().__init__(level)
        self._recorder = recorder
        self._busy = threading.local()
        self.setFormatter(logging.Formatter("%(message)s"))

    def emit(self, record: logging.LogRecord) -> None:
        if getattr(self._busy, "active", False) or not self._recorder.accepting:
            return  # no log lines before open or after close/failure
        self._busy.active = True
        try:
            time_ns = int(record.created * 1e9)
            message = channels.log_message(time_ns, record.levelno, self.format(record), record.name,
                                           record.pathname, record.lineno)
            self._recorder.write(channels.TOPIC_LOG, message, time_ns)
        except Exception:
            self.handleError(record)
        finally:
            self._busy.active = False
