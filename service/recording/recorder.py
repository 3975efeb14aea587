"""The MCAP recorder: every signal of a run, written off the control loop, safe against crashes.

The caller's side (the event loop, the scenario runner, driver callbacks,
logging from any thread) only appends records to a bounded queue: ``write*`` and
``tap`` never block and never raise; when the queue is full the record is
dropped and counted. A writer thread turns records into JSON, feeds the
``mcap`` writer (which compresses chunks) and owns the file. Callers never wake
it (a wake-up per record costs the caller a lock and both threads a context
switch, hundreds of times a second): it looks at the queue every
``WRITER_INTERVAL_S`` and handles what came meanwhile in one go.

Crash safety. ``mcap.writer.Writer.flush()`` (public since mcap 1.4) ends the
chunk in progress, writes it with its message index and flushes the stream.
The writer thread calls it every ``flush_interval_s``, so a process killed
with SIGKILL leaves a file whose data up to the last flush is in the kernel;
``os.fsync`` every ``fsync_interval_s`` bounds what a power cut loses. Such a
file has no summary or footer; on the next start the recorder recovers it
(:mod:`service.recording.mcap_recovery`) into ``<name>.recovered.mcap`` and, once that
file is complete and fsync'd, deletes the original. A file that cannot be
recovered (not MCAP, no header) is renamed ``<name>.unrecoverable`` and kept.
Files being written are held with an exclusive ``flock``, so a recorder never
"recovers" a file another live process is still writing.

Failure. Any ``OSError`` while writing (ENOSPC, EROFS, EIO...) stops the
recording with one logged error that names the path and the errno;
:attr:`Recorder.failed` tells the cause, and later records are counted as
dropped. The caller decides whether to keep controlling. Only :meth:`open`
raises (:class:`RecorderError`), for a directory that cannot be written.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import fcntl
import logging
import os
import platform
import re
import socket
import threading
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import metadata as importlib_metadata
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Final, Literal, Self

from mcap.writer import CompressionType, Writer

from service.recording import channels
from service.recording.mcap_recovery import RecoveryError, is_complete, recover, recovered_path
from service.tracking.telemetry import TrackerStep
from service.tracking.types import WheelFeedback

logger = logging.getLogger(__name__)

Compression = Literal["zstd", "lz4", "none"]
_COMPRESSION: Final[Mapping[str, CompressionType]] = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}

#: How often /recorder/stats is written, at most (also at the end of each file).
STATS_INTERVAL_S: Final = 1.0
#: How long close() waits for a recovery of an old file to finish before interrupting it.
RECOVERY_CLOSE_WAIT_S: Final = 10.0
#: How long the writer thread sleeps between looks at its queue (what a record may wait before it is
#: encoded; a crash loses at most ``flush_interval_s`` anyway).
WRITER_INTERVAL_S: Final = 0.05
#: Items the writer thread handles before it looks at its clocks again.
_BATCH: Final = 256
#: Items the writer thread handles before it lets other threads have the GIL: without this it keeps the
#: interpreter for a whole batch (milliseconds), and the control loop waits up to the switch interval
#: (5 ms) for it, which a 1 kHz loop cannot.
_ITEMS_PER_GIL_YIELD: Final = 8
_PREFIX_RE: Final = re.compile(r"^[A-Za-z0-9_.-]+$")


class RecorderError(Exception):
    """The recorder cannot start: the directory cannot be created or written (EACCES,
    EROFS, ENOSPC, a path under a regular file), or a constructor argument is invalid."""


@dataclass(frozen=True, slots=True)
class RecorderFailure:
    """Why the recording stopped."""

    path: Path
    errno: int | None
    message: str

    def __str__(self) -> str:
        return self.message


@dataclass(frozen=True, slots=True)
class RecorderStats:
    messages_written: int
    messages_dropped: int
    messages_rejected: int
    bytes_written: int
    file_index: int
    queue_depth: int


def _errno_text(exc: OSError) -> str:
    code = exc.errno
    if code is None:
        return str(exc)
    name = errno.errorcode.get(code, str(code))
    return f"{exc.strerror or os.strerror(code)} ({name}, errno {code})"


def _fsync_directory(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _package_version() -> str:
    try:
        return importlib_metadata.version("neurotrack")
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


# Queue items: (kind, topic, payload, log_time_ns, message_count)
_Item = tuple[int, str, Any, int, int]
_KIND_MESSAGE: Final = 0
_KIND_STEP: Final = 1
_STOP: Final[_Item] = (-1, "", None, 0, 0)


class _OpenFile:
    """One MCAP file of the run, open for writing and locked."""

    def __init__(self, path: Path, compression: CompressionType, chunk_size: int) -> None:
        self.path = path
        self.stream: IO[bytes] = path.open("xb")
        try:
            fcntl.flock(self.stream.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            self.writer = Writer(self.stream, chunk_size=chunk_size, compression=compression)
            self.writer.start(profile="", library=f"neurotrack {_package_version()}")
        except BaseException:
            self.stream.close()
            raise
        self.channel_ids: dict[str, int] = {}
        self.opened_monotonic_s = time.monotonic()
        self.unflushed_messages = 0

    def size_bytes(self) -> int:
        return self.stream.tell()

    def close_quietly(self) -> None:
        with contextlib.suppress(OSError, ValueError):
            self.stream.close()


class Recorder:
    """Writes a run's records to MCAP files in ``directory``.

    Files are named ``<run_prefix>-<UTC start>-<index>.mcap`` (e.g.
    ``neurotrack-20261212T182233Z-000.mcap``); a new file starts (index + 1)
    when the current one reaches ``rotate_max_bytes`` (checked between batches,
    so a file may pass it by about one chunk) or is ``rotate_max_duration_s``
    old. Every file is complete in itself: schemas, channels, the metadata
    records (``neurotrack.config`` as given in ``metadata``, ``neurotrack.run``
    added here) and the fixed ``map -> local_ned`` transform.

    ``queue_max_messages`` is how many write calls may wait for the writer
    thread (a step, which writes four messages, takes one place). At 100 Hz
    with wheel feedback and raw traffic a daemon makes some 700 calls a second.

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
        if compression not in _COMPRESSION:
            problems.append(f"compression={compression!r} (one of {', '.join(_COMPRESSION)})")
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
        self._chunk_size = chunk_size_bytes
        self._recover_on_start = recover_on_start
        self._metadata = checked_metadata
        # deque.append and popleft are atomic: the callers' side takes no lock.
        self._queue: deque[_Item] = deque()
        self._queue_max = queue_max_messages

        self._lock = threading.Lock()
        self._state: Literal["new", "open", "closing", "closed"] = "new"
        self._accepting = False
        self._stop_event = threading.Event()
        self._recovery_stop = threading.Event()
        self._writer_thread: threading.Thread | None = None
        self._recovery_thread: threading.Thread | None = None
        self._file: _OpenFile | None = None
        #: The file being opened or written (named by a failure).
        self._active_path = self.directory
        self._failure: RecorderFailure | None = None
        self._run_stamp = ""
        self._run_id = ""
        self._run_start_ns = 0
        self._file_index = 0
        self._files: list[Path] = []
        self._bytes_closed_files = 0

        self._written = 0
        self._dropped = 0
        self._rejected = 0
        self._bytes = 0
        self._overflow_warned = False
        self._rejected_topics: set[str] = set()
        self.recovered: list[Path] = []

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
                                f"{_errno_text(exc)}") from exc
        now_ns = time.time_ns()
        self._run_start_ns = now_ns
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(now_ns / 1e9))
        self._run_stamp = self._unique_stamp(stamp)
        self._run_id = f"{self.run_prefix}-{self._run_stamp}"
        try:
            self._file = self._open_file(0)
            _fsync_directory(self.directory)
        except OSError as exc:
            self._state = "closed"
            raise RecorderError(f"cannot write a recording in {self.directory}: "
                                f"{_errno_text(exc)}") from exc
        self._accepting = True
        self._writer_thread = threading.Thread(target=self._writer_main, name="mcap-recorder", daemon=True)
        self._writer_thread.start()
        if self._recover_on_start:
            self._recovery_thread = threading.Thread(target=self._recover_leftovers, name="mcap-recovery",
                                                     daemon=True)
            self._recovery_thread.start()
        logger.info("recording to %s", self._file.path)

    def close(self) -> None:
        """Write what is queued, finish the file (summary, indexes), fsync, stop the threads.
        Safe to call twice, and after a failure. Blocks until done: from asyncio use
        :meth:`aclose` (``async with`` does)."""
        with self._lock:
            if self._state in ("new", "closed"):
                self._state = "closed"
                return
            if self._state == "closing":
                wait_only = True
            else:
                wait_only = False
                self._state = "closing"
                self._accepting = False
        if not wait_only:
            self._queue.append(_STOP)
            self._stop_event.set()  # wakes the writer thread
        if self._writer_thread is not None:
            self._writer_thread.join()
        if self._recovery_thread is not None:
            # Let a recovery in progress finish, unless it would hold the shutdown up for long:
            # an interrupted recovery leaves the original in place and is tried again next start.
            self._recovery_thread.join(RECOVERY_CLOSE_WAIT_S)
            self._recovery_stop.set()
            self._recovery_thread.join()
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
        return self._failure

    @property
    def files(self) -> list[Path]:
        """This run's files, in order (the last one may still be open)."""
        return list(self._files)

    @property
    def run_id(self) -> str:
        return self._run_id

    def stats(self) -> RecorderStats:
        return RecorderStats(
            messages_written=self._written,
            messages_dropped=self._dropped,
            messages_rejected=self._rejected,
            bytes_written=self._bytes,
            file_index=self._file_index,
            queue_depth=len(self._queue),
        )

    def write(self, topic: str, message: dict[str, Any], log_time_ns: int | None = None) -> None:
        """Queue one message on ``topic`` (one of :data:`service.recording.channels.CHANNELS`).

        Never blocks, never raises. The recorder takes the dict over: the caller must
        not change it afterwards. ``log_time_ns`` defaults to the wall clock now.
        """
        self._put((_KIND_MESSAGE, topic, message, time.time_ns() if log_time_ns is None else log_time_ns, 1))

    def tap(self, topic: str, message: dict[str, Any]) -> None:
        """A :data:`drivers.interfaces.RawTap`: raw driver traffic on its own channel."""
        self._put((_KIND_MESSAGE, topic, message, time.time_ns(), 1))

    def write_step(self, step: TrackerStep, log_time_ns: int | None = None) -> None:
        """Queue a control step: ``/tracker/step``, ``/pose``, ``/desired_pose`` and ``/tf``.

        A lock-step simulation may pass ``log_time_ns`` (e.g. its start plus ``t_s``),
        so that the log plays back at the simulated pace."""
        self._put((_KIND_STEP, channels.TOPIC_STEP, step,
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

    # --- caller side internals ----------------------------------------------------------------

    def _put(self, item: _Item) -> None:
        if not self._accepting:
            self._count_dropped(item[4])
            return
        if len(self._queue) < self._queue_max:
            self._queue.append(item)
            return
        self._count_dropped(item[4])
        if not self._overflow_warned:
            self._overflow_warned = True
            logger.warning("recorder queue full (%d waiting): dropping records, counted in %s",
                           self._queue_max, channels.TOPIC_RECORDER_STATS)

    def _count_dropped(self, count: int) -> None:
        with self._lock:
            self._dropped += count

    # --- files --------------------------------------------------------------------------------

    def _unique_stamp(self, stamp: str) -> str:
        candidate, n = stamp, 1
        while any(self.directory.glob(f"{self.run_prefix}-{candidate}-*")):
            n += 1
            candidate = f"{stamp}.{n}"
        return candidate

    def _path_for(self, index: int) -> Path:
        return self.directory / f"{self.run_prefix}-{self._run_stamp}-{index:03d}.mcap"

    def _open_file(self, index: int) -> _OpenFile:
        path = self._path_for(index)
        self._active_path = path
        opened = _OpenFile(path, _COMPRESSION[self.compression], self._chunk_size)
        self._files.append(path)
        self._file_index = index
        try:
            for name, record in self._metadata.items():
                opened.writer.add_metadata(name, record)
            opened.writer.add_metadata(channels.METADATA_RUN, self._run_metadata(index))
            self._add_map_transform(opened)
            opened.writer.flush()  # type: ignore[no-untyped-call]  # mcap 1.6 leaves it untyped
        except BaseException:
            opened.close_quietly()
            raise
        return opened

    def _run_metadata(self, index: int) -> dict[str, str]:
        return {
            "run_id": self._run_id,
            "start_time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(self._run_start_ns / 1e9)),
            "start_time_ns": str(self._run_start_ns),
            "hostname": socket.gethostname(),
            "version": _package_version(),
            "python": platform.python_version(),
            "pid": str(os.getpid()),
            "file_index": str(index),
            "compression": self.compression,
            "flush_interval_s": repr(self.flush_interval_s),
        }

    def _add(self, opened: _OpenFile, topic: str, data: bytes, log_time_ns: int) -> None:
        channel_id = opened.channel_ids.get(topic)
        if channel_id is None:
            spec = channels.CHANNELS[topic]
            schema_id = opened.writer.register_schema(spec.schema_name, channels.SCHEMA_ENCODING,
                                                      spec.schema_bytes())
            channel_id = opened.writer.register_channel(topic, channels.MESSAGE_ENCODING, schema_id)
            opened.channel_ids[topic] = channel_id
        opened.writer.add_message(channel_id, log_time_ns, data, log_time_ns)
        opened.unflushed_messages += 1

    def _add_map_transform(self, opened: _OpenFile) -> None:
        """The fixed ``map -> local_ned`` transform: at the start of each file and with each stats tick,
        so Foxglove has it wherever playback starts."""
        now_ns = time.time_ns()
        self._add(opened, channels.TOPIC_TF, channels.encode(channels.map_transform_message(now_ns)), now_ns)

    def _finish_file(self, opened: _OpenFile) -> None:
        self._active_path = opened.path
        self._write_stats(opened)
        opened.writer.finish()  # type: ignore[no-untyped-call]
        opened.stream.flush()
        os.fsync(opened.stream.fileno())
        size = opened.stream.tell()
        opened.stream.close()
        self._written += opened.unflushed_messages
        opened.unflushed_messages = 0
        self._bytes_closed_files += size
        self._bytes = self._bytes_closed_files

    def _flush(self, opened: _OpenFile) -> None:
        opened.writer.flush()  # type: ignore[no-untyped-call]  # mcap 1.6 leaves it untyped
        self._written += opened.unflushed_messages
        opened.unflushed_messages = 0
        self._bytes = self._bytes_closed_files + opened.size_bytes()

    def _write_stats(self, opened: _OpenFile) -> None:
        queue_depth = len(self._queue)
        message = {
            "t_monotonic_s": time.monotonic(),
            "run_id": self._run_id,
            "file_index": self._file_index,
            "messages_written": self._written + opened.unflushed_messages + 1,
            "messages_dropped": self._dropped,
            "messages_rejected": self._rejected,
            "bytes_written": self._bytes_closed_files + opened.size_bytes(),
            "queue_depth": queue_depth,
        }
        if self._overflow_warned and queue_depth < self._queue_max // 2:
            self._overflow_warned = False  # the next overflow is a new episode, worth a warning
        self._add(opened, channels.TOPIC_RECORDER_STATS, channels.encode(message), time.time_ns())

    # --- the writer thread --------------------------------------------------------------------

    def _writer_main(self) -> None:
        try:
            self._writer_loop()
        except OSError as exc:
            self._fail(self._active_path, exc)
        except BaseException as exc:  # a bug must not kill recording silently
            logger.exception("recorder writer thread failed")
            self._fail(self._active_path, exc)
        finally:
            if self._failure is not None:
                self._discard_until_stopped()

    def _writer_loop(self) -> None:
        now = time.monotonic()
        next_stats = now + min(STATS_INTERVAL_S, self.flush_interval_s)
        next_flush = now + self.flush_interval_s
        next_fsync = now + self.fsync_interval_s
        closing = False
        while True:
            opened = self._file
            assert opened is not None
            closing = closing or self._stop_event.is_set()
            # Once close() was called, everything queued before it is written (rotating as usual).
            wait_s = None if closing else max(0.0, min(next_stats, next_flush) - time.monotonic())
            handled = self._take_batch(opened, wait_s)
            if closing and handled == 0:
                break
            now = time.monotonic()
            if self._rotation_due(opened, now):
                self._rotate(opened)
                now = time.monotonic()
                next_stats = now + min(STATS_INTERVAL_S, self.flush_interval_s)
                next_flush = now + self.flush_interval_s
                next_fsync = now + self.fsync_interval_s
                continue
            if now >= next_stats:
                self._write_stats(opened)
                self._add_map_transform(opened)
                next_stats = now + min(STATS_INTERVAL_S, self.flush_interval_s)
            if now >= next_flush:
                self._flush(opened)
                next_flush = now + self.flush_interval_s
            if now >= next_fsync:
                os.fsync(opened.stream.fileno())
                next_fsync = now + self.fsync_interval_s
        opened = self._file
        assert opened is not None
        self._finish_file(opened)
        _fsync_directory(self.directory)
        logger.info("recording finished: %s (%d messages, %d dropped)", opened.path, self._written,
                    self._dropped)

    def _take_batch(self, opened: _OpenFile, wait_s: float | None) -> int:
        """Handle up to ``_BATCH`` queued items; when there are none, first sleep up to ``wait_s``
        (at most ``WRITER_INTERVAL_S``; None: not at all, and close() cuts it short). Returns how
        many were handled (the stop sentinel is not counted)."""
        items = self._queue
        if not items and wait_s is not None:
            self._stop_event.wait(min(wait_s, WRITER_INTERVAL_S))
        handled = 0
        while items and handled < _BATCH:
            item = items.popleft()
            if item is not _STOP:
                self._handle(opened, item)
                handled += 1
                if handled % _ITEMS_PER_GIL_YIELD == 0:
                    time.sleep(0)  # releases the GIL: a waiting event loop runs now, not in 5 ms
        return handled

    def _rotation_due(self, opened: _OpenFile, now: float) -> bool:
        if self.rotate_max_bytes is not None and opened.size_bytes() >= self.rotate_max_bytes:
            return True
        return (self.rotate_max_duration_s is not None
                and now - opened.opened_monotonic_s >= self.rotate_max_duration_s)

    def _rotate(self, opened: _OpenFile) -> None:
        self._finish_file(opened)
        self._file = self._open_file(self._file_index + 1)
        _fsync_directory(self.directory)
        logger.info("recording continues in %s", self._file.path)

    def _handle(self, opened: _OpenFile, item: _Item) -> None:
        kind, topic, payload, log_time_ns, count = item
        try:
            if isinstance(log_time_ns, bool) or not isinstance(log_time_ns, int) or not 0 <= log_time_ns < 2**64:
                raise ValueError(f"log_time_ns={log_time_ns!r} is not an unsigned 64-bit nanosecond time")
            if kind == _KIND_STEP:
                encoded = [(t, channels.encode(m)) for t, m in channels.step_messages(payload, log_time_ns)]
            else:
                if topic not in channels.CHANNELS:
                    raise ValueError(f"unknown topic {topic!r} (not in service.recording.channels.CHANNELS)")
                encoded = [(topic, channels.encode(payload))]
        except (TypeError, ValueError, AttributeError) as exc:
            with self._lock:
                self._rejected += count
            if topic not in self._rejected_topics:
                self._rejected_topics.add(topic)
                logger.warning("recorder refused a message on %s: %s (further ones on this topic are "
                               "counted in %s, not logged)", topic, exc, channels.TOPIC_RECORDER_STATS)
            return
        for t, data in encoded:
            self._add(opened, t, data, log_time_ns)

    def _fail(self, path: Path, exc: BaseException) -> None:
        self._accepting = False
        code = exc.errno if isinstance(exc, OSError) else None
        detail = _errno_text(exc) if isinstance(exc, OSError) else f"{type(exc).__name__}: {exc}"
        lost = 0
        if self._file is not None:
            lost = self._file.unflushed_messages
            self._file.unflushed_messages = 0
            self._file.close_quietly()
        with self._lock:
            self._dropped += lost
        self._failure = RecorderFailure(path=path, errno=code,
                                        message=f"recording stopped: cannot write {path}: {detail}")
        logger.error("%s; the run goes on unrecorded (%d unflushed messages lost; the file is recovered on "
                     "the next start)", self._failure.message, lost)

    def _discard_until_stopped(self) -> None:
        """After a failure: keep the queue empty (counting drops) until close()."""
        while True:
            stopped = self._stop_event.wait(0.5)
            while self._queue:
                item = self._queue.popleft()
                if item is _STOP:
                    return
                self._count_dropped(item[4])
            if stopped:
                return

    # --- recovery of files a crash left -------------------------------------------------------

    def _recover_leftovers(self) -> None:
        for stale in sorted(self.directory.glob(f"{self.run_prefix}-*.recovered.mcap.tmp")):
            with contextlib.suppress(OSError):
                stale.unlink()
        own = set(self._files)
        for path in sorted(self.directory.glob(f"{self.run_prefix}-*.mcap")):
            if self._recovery_stop.is_set():
                return
            if path in own or path.name.endswith(".recovered.mcap") or path in set(self._files):
                continue
            try:
                self._recover_one(path)
            except Exception:
                logger.exception("recovery of %s failed", path)

    def _recover_one(self, path: Path) -> None:
        if is_complete(path):
            return
        try:
            probe = path.open("rb")
        except OSError:
            return
        with probe:
            try:
                fcntl.flock(probe.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                logger.debug("%s is being written by another process; not recovering it", path)
                return
            out = recovered_path(path)
            try:
                report = recover(path, out, stop=self._recovery_stop)
            except RecoveryError as exc:
                if self._recovery_stop.is_set():
                    return
                kept = path.with_name(path.name + ".unrecoverable")
                with contextlib.suppress(OSError):
                    path.rename(kept)
                logger.warning("cannot recover %s: %s; kept as %s", path, exc, kept.name)
                return
            except OSError as exc:
                logger.warning("cannot recover %s into %s: %s", path, out, _errno_text(exc))
                return
            if not is_complete(out):
                logger.warning("recovered file %s does not read back complete; keeping %s", out, path)
                return
            path.unlink()
        self.recovered.append(out)
        logger.warning("recovered %s: %d messages on %d channels into %s (%d bytes cut: %s)", path.name,
                       report.messages, report.channels, out.name, report.truncated_bytes,
                       report.damage or "none")


class _LogHandler(logging.Handler):
    """Log records to ``/log`` (``foxglove.Log``). Lines logged before :meth:`Recorder.open`, after
    :meth:`Recorder.close` or after a failure are not recorded (and not counted as dropped)."""

    def __init__(self, recorder: Recorder, level: int) -> None:
        super().__init__(level)
        self._recorder = recorder
        self._busy = threading.local()
        self.setFormatter(logging.Formatter("%(message)s"))

    def emit(self, record: logging.LogRecord) -> None:
        if getattr(self._busy, "active", False) or not self._recorder._accepting:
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
